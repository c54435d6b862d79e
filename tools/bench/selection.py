"""Time one question selection (scoring the whole in-context pool) per posterior engine.

What is timed is one call of `score_pool(model, pool, engine, criterion)`: every question of
the in-context pool at a step s > 1 (previous action 0, current action 1, neither of them the
end action) is evaluated and scored, which is what a learner does before it may ask. For K
actions and |F| adverbs the pool holds |F| PFQ + (K - 1)|F| FFQ + (K - 2) PDQ + (K - 1)(K - 2)/2
FDQ questions: 62 for K = 9 and the default three adverbs (3 + 24 + 7 + 28); the count is
checked before anything is timed.

Engines:
- literal:    MonteCarloEngine(fresh_samples=True, n_samples=N), the paper's Algorithm 3 as
              written: N fresh samples for every question and every answer, one thread;
- montecarlo: MonteCarloEngine(n_samples=N): one draw of N samples shared by all questions on a
              row, in the engine's default number of threads;
- exact:      ExactEngine, the default engine (1-D / 2-D quadrature, no samples), without
              its memo of evaluations (memo_size=0): each call computes the whole pool.
All three are timed at K = 9; the exact engine (and, with --montecarlo-growth, the Monte-Carlo
one) also at every K of --ks, to show how selection grows with the task.

Model state: `TaskModel.from_prior(Task.synthetic(K))` (uniform Dir(1, ..., 1) on pi and every
row of T), plus a fixed sprinkle of counts so that rows are not uniform: with
rng = numpy.random.default_rng(seed), `start += rng.integers(0, 4, size=K)` and then
`transitions += rng.integers(0, 4, size=(K, K))`. The Monte-Carlo engines draw from their own
Generator, seeded from (seed, 1).

Each measurement: the engine is built first (the exact engine tabulates its memberships in its
constructor; that set-up is not part of a selection and is not timed, but its duration is
recorded in the metadata; engines of equal memberships share the tables, so after the first
it is near 0), then one warm-up call (not timed), then --repeats timed calls, each timed with
time.perf_counter with the garbage collector paused (as timeit does). Reported: the median,
the minimum and the 90th percentile (linear interpolation), in milliseconds, and the median
CPU time of the process over a call (time.process_time, all threads): on a shared machine it
moves less with other processes' load than the wall time.

Written to --out: bench.json, with flat keys `selection_ms.<engine>.<K>.median` / `.min` / `.p90`
/ `.cpu_median` / `.runs` (the list of every timed call, ms) and `pool_size.<K>`, plus a "meta"
object (date, versions, CPUs, load average, N, criterion, repeats, seed); and
selection_growth.png, the median
selection time against K (log scale) for the exact engine, with the K = 9 medians of the other
engines as markers. Both files are written atomically (a temporary file, then os.replace).

The paper's figure, 4.2 +- 0.2 s to score 72 queries (Matlab, an i7 laptop), is shown as a
reference row; it is not a measurement on this machine.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from datetime import UTC, datetime
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskpref.tools.report.output import write_atomically, write_json
from taskpref.tools.report.progress import TerminalBar
from taskpref.tools.report.stats import load_average, machine, ms, show, summary, table

if TYPE_CHECKING:
    import numpy as np
    from taskpref.services.core import Kind, PosteriorEngine, Question, Task, TaskModel

__all__ = ["add_arguments", "run", "BenchConfig", "Measurement", "run_bench"]

ENGINES = ("literal", "montecarlo", "exact")
CRITERIA = ("entropy", "mutual_information", "risk")  # the core's Criterion values
DEFAULT_REPEATS = {"literal": 3, "montecarlo": 11, "exact": 25}
HEADLINE_K = 9
HEADLINE_POOL = 62  # 3 PFQ + 24 FFQ + 7 PDQ + 28 FDQ at K = 9 with the default three adverbs
MIN_K = 3  # previous 0 and current 1 must both differ from the end action K - 1
PREVIOUS, CURRENT = 0, 1
# Racca & Kyrki (HRI 2018): scoring 72 queries took 4.2 +- 0.2 s (Matlab, i7 laptop).
PAPER_MS, PAPER_SD_MS, PAPER_QUERIES = 4200.0, 200.0, 72

JSON_NAME = "bench.json"
PLOT_NAME = "selection_growth.png"


# -- configuration ------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchConfig:
    """A validated benchmark configuration.

    engines: engines to time, in ENGINES order.
    ks:      task sizes for the growth of the exact engine (K = 9 is always timed).
    repeats: timed calls per engine.
    """

    engines: tuple[str, ...]
    ks: tuple[int, ...]
    n_samples: int = 100_000
    criterion: str = "entropy"  # one of CRITERIA
    repeats: dict[str, int] = field(default_factory=lambda: dict(DEFAULT_REPEATS))
    seed: int = 0
    montecarlo_growth: bool = False
    blas_threads: int | None = None

    def plan(self) -> list[tuple[str, int]]:
        """(engine, K) pairs to measure: every engine at K = 9 first, then the growth."""
        pairs = [(e, HEADLINE_K) for e in self.engines]
        growth = [e for e in ("exact", "montecarlo") if e in self.engines]
        if not self.montecarlo_growth:
            growth = [e for e in growth if e == "exact"]
        for engine in growth:
            pairs += [(engine, k) for k in self.ks if k != HEADLINE_K]
        return pairs


def _parse_ks(text: str) -> tuple[int, ...]:
    try:
        ks = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ValueError(
            f"--ks: expected comma-separated integers (e.g. 5,9,15), got {text!r}"
        ) from None
    if not ks:
        raise ValueError(f"--ks: expected at least one K, got {text!r}")
    if min(ks) < MIN_K:
        raise ValueError(f"--ks: every K must be at least {MIN_K}, got {min(ks)}")
    return tuple(sorted(set(ks)))


def _parse_engines(text: str) -> tuple[str, ...]:
    names = [part.strip() for part in text.split(",") if part.strip()]
    unknown = [n for n in names if n not in ENGINES]
    if unknown or not names:
        raise ValueError(
            f"--engines: expected a comma-separated subset of {','.join(ENGINES)}, got {text!r}"
        )
    return tuple(e for e in ENGINES if e in names)


def _repeats(args: argparse.Namespace, engines: tuple[str, ...]) -> dict[str, int]:
    if args.repeats_scale <= 0:
        raise ValueError(f"--repeats-scale must be positive, got {args.repeats_scale:g}")
    out = {}
    for engine in engines:
        own = getattr(args, f"repeats_{engine}")
        if own is not None:
            n, option = own, f"--repeats-{engine}"
        elif args.repeats is not None:
            n, option = args.repeats, "--repeats"
        else:
            n, option = max(1, round(DEFAULT_REPEATS[engine] * args.repeats_scale)), None
        if n < 1:
            raise ValueError(f"{option}: at least one timed call is needed, got {n}")
        out[engine] = int(n)
    return out


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """Validate the command line; ValueError names the offending option."""
    engines = _parse_engines(args.engines)
    if args.samples < 2:
        raise ValueError(f"--samples must be at least 2, got {args.samples}")
    if args.blas_threads is not None and args.blas_threads < 1:
        raise ValueError(f"--blas-threads must be at least 1, got {args.blas_threads}")
    return BenchConfig(
        engines=engines,
        ks=_parse_ks(args.ks),
        n_samples=args.samples,
        criterion=args.criterion,
        repeats=_repeats(args, engines),
        seed=args.seed,
        montecarlo_growth=args.montecarlo_growth,
        blas_threads=args.blas_threads,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=100_000, metavar="N",
                        help="Monte-Carlo samples N per row (default: 100000, the paper's)")
    parser.add_argument("--criterion", choices=CRITERIA, default="entropy",
                        help="selection criterion (default: entropy, the paper's)")
    parser.add_argument("--ks", default="5,9,15,30,50", metavar="K,K,...",
                        help="task sizes for the growth curve (default: 5,9,15,30,50)")
    parser.add_argument("--engines", default=",".join(ENGINES), metavar="E,E,...",
                        help=f"engines to time (default: {','.join(ENGINES)})")
    parser.add_argument("--montecarlo-growth", action="store_true",
                        help="time the montecarlo engine at every K of --ks too")
    parser.add_argument("--repeats", type=int, default=None, metavar="N",
                        help="timed calls for every engine (default: exact 25, montecarlo 11,"
                             " literal 3)")
    for engine in ENGINES:
        parser.add_argument(f"--repeats-{engine}", type=int, default=None, metavar="N",
                            help=f"timed calls for the {engine} engine (overrides --repeats)")
    parser.add_argument("--repeats-scale", type=float, default=1.0, metavar="X",
                        help="multiply the default repeats by X (at least one call each)")
    parser.add_argument("--blas-threads", type=int, default=None, metavar="N",
                        help="limit BLAS to N threads while timing (default: the library's own)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the model's counts and of the samplers (default: 0)")
    parser.add_argument("--out", type=Path, default=Path("out/bench"), metavar="DIR",
                        help="where bench.json and selection_growth.png go (default: out/bench)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress and no table; only the paths written")


# -- the measurement ----------------------------------------------------------------------


@dataclass(frozen=True)
class Measurement:
    """Timed selections of one engine at one K; runs_ms, cpu_ms (repeats,) in milliseconds.

    cpu_ms is the process's CPU time over each call (all its threads): on a shared machine
    it moves less with other processes' load than the wall time does.
    """

    engine: str
    k: int
    pool_size: int
    runs_ms: np.ndarray
    setup_ms: float
    cpu_ms: np.ndarray

    @cached_property
    def stats(self) -> dict[str, Any]:
        return summary(self.runs_ms)

    @property
    def median(self) -> float:
        return self.stats["median"]

    @property
    def min(self) -> float:
        return self.stats["min"]

    @property
    def p90(self) -> float:
        return self.stats["p90"]

    @property
    def cpu_median(self) -> float:
        return summary(self.cpu_ms)["median"]


def bench_model(k: int, seed: int) -> tuple[Task, TaskModel]:
    """The synthetic task of k actions and its prior plus the seeded sprinkle of counts."""
    import numpy as np
    from taskpref.services.core import Task, TaskModel

    task = Task.synthetic(k)
    model = TaskModel.from_prior(task)
    rng = np.random.default_rng(seed)
    model.start += rng.integers(0, 4, size=k)
    model.transitions += rng.integers(0, 4, size=(k, k))
    return task, model


def expected_pool(k: int, n_adverbs: int) -> dict[Kind, int]:
    """Question counts per kind at a step s > 1 away from the end action (method §2)."""
    from taskpref.services.core import Kind

    return {
        Kind.PFQ: n_adverbs,
        Kind.FFQ: (k - 1) * n_adverbs,
        Kind.PDQ: k - 2,
        Kind.FDQ: (k - 1) * (k - 2) // 2,
    }


def bench_pool(task: Task) -> list[Question]:
    """The in-context pool at previous action 0, current action 1; its size is checked."""
    from taskpref.services.core import question_pool

    pool = question_pool(task, PREVIOUS, CURRENT)
    expected = expected_pool(task.k, len(task.adverbs))
    got = Counter(q.kind for q in pool)
    if dict(got) != expected:
        raise RuntimeError(f"pool at K = {task.k} has {dict(got)}, expected {expected}")
    if task.k == HEADLINE_K and len(task.adverbs) == 3 and len(pool) != HEADLINE_POOL:
        raise RuntimeError(f"pool at K = 9 has {len(pool)} questions, expected {HEADLINE_POOL}")
    return pool


def make_engine(name: str, task: Task, config: BenchConfig) -> PosteriorEngine:
    import numpy as np
    from taskpref.services.core import ExactEngine, MonteCarloEngine

    rng = np.random.default_rng([config.seed, 1])
    if name == "literal":
        return MonteCarloEngine(task.memberships, n_samples=config.n_samples, rng=rng,
                                fresh_samples=True)
    if name == "montecarlo":
        return MonteCarloEngine(task.memberships, n_samples=config.n_samples, rng=rng)
    if name == "exact":
        # Without its memo: every timed call scores the same model, which the memo would
        # answer from memory; a selection on a new state computes everything.
        return ExactEngine(task.memberships, memo_size=0)
    raise ValueError(f"unknown engine {name!r}")


@contextmanager
def _gc_paused() -> Iterator[None]:
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def measure(
    engine_name: str, k: int, config: BenchConfig, tick: Callable[[], None] = lambda: None
) -> Measurement:
    """Build the engine (untimed), warm it up once (untimed), then time `repeats` selections.

    tick is called after every call, warm-up included (progress).
    """
    import numpy as np
    from taskpref.services.core import Criterion, score_pool

    criterion = Criterion(config.criterion)
    task, model = bench_model(k, config.seed)
    pool = bench_pool(task)
    t0 = time.perf_counter()
    engine = make_engine(engine_name, task, config)
    setup_ms = (time.perf_counter() - t0) * 1e3
    score_pool(model, pool, engine, criterion)
    tick()
    runs = np.empty(config.repeats[engine_name])
    cpu = np.empty_like(runs)
    gc.collect()
    for n in range(runs.size):
        with _gc_paused():
            c0, t0 = time.process_time(), time.perf_counter()
            score_pool(model, pool, engine, criterion)
            runs[n] = time.perf_counter() - t0
            cpu[n] = time.process_time() - c0
        tick()
    return Measurement(engine_name, k, len(pool), runs * 1e3, setup_ms, cpu * 1e3)


class _Progress(TerminalBar):
    """A rich progress bar on stderr when it is a terminal, plain lines otherwise, or nothing."""

    def __init__(self, total_calls: int, quiet: bool):
        super().__init__("bench", total_calls, quiet)

    def start(self, engine: str, k: int, calls: int) -> Callable[[], None]:
        label = f"{engine} K={k}"
        if self.bar is not None:
            self.bar.update(self.task, description=label)
            return lambda: self.bar.advance(self.task)
        if not self.quiet:
            print(f"bench: {label}: 1 warm-up + {calls - 1} timed calls ...",
                  file=sys.stderr, flush=True)
        return lambda: None

    def done(self, m: Measurement) -> None:
        if self.bar is None and not self.quiet:
            print(f"bench: {m.engine} K={m.k}: {m.pool_size} questions, median {m.median:.2f} ms",
                  file=sys.stderr, flush=True)


def run_bench(config: BenchConfig, quiet: bool = False) -> list[Measurement]:
    """Every measurement of the plan, in plan order."""
    from threadpoolctl import threadpool_limits

    plan = config.plan()
    total = sum(1 + config.repeats[e] for e, _ in plan)
    results = []
    limit = (
        nullcontext() if config.blas_threads is None
        else threadpool_limits(limits=config.blas_threads, user_api="blas")
    )
    with limit, _Progress(total, quiet) as progress:
        for engine, k in plan:
            tick = progress.start(engine, k, 1 + config.repeats[engine])
            m = measure(engine, k, config, tick)
            progress.done(m)
            results.append(m)
    return results


# -- reporting ----------------------------------------------------------------------------


def _headline(results: list[Measurement], engine: str) -> Measurement | None:
    return next((m for m in results if m.engine == engine and m.k == HEADLINE_K), None)


def _speedup(reference: Measurement | None, median: float) -> str:
    if reference is None:
        return "-"
    x = reference.median / median
    return f"{x:.0f}x" if x >= 100 else f"{x:.1f}x" if x >= 1 else f"{x:.2g}x"


def render_table(results: list[Measurement], config: BenchConfig):
    """The results as a table: K = 9 rows, the paper's figure, then the growth rows."""
    literal, montecarlo = _headline(results, "literal"), _headline(results, "montecarlo")
    t = table(
        f"One question selection, milliseconds ({config.criterion}; N = {config.n_samples:,})",
        ("engine", "K", "pool", "median", "min", "p90", "cpu", "per q", "x lit", "x mc"),
        caption="cpu: median CPU time of the process (all threads) per selection.\n"
                "x lit / x mc: speed-up over the K = 9 median of literal / montecarlo.\n"
                f"paper: Racca & Kyrki's {PAPER_MS / 1e3:.1f} +- {PAPER_SD_MS / 1e3:.1f} s"
                f" for {PAPER_QUERIES} queries (Matlab, i7 laptop), not measured here.",
    )
    headline = [m for m in results if m.k == HEADLINE_K]
    growth = sorted((m for m in results if m.k != HEADLINE_K), key=lambda m: (m.engine, m.k))
    for m in headline:
        t.add_row(
            m.engine, str(m.k), str(m.pool_size), ms(m.median), ms(m.min), ms(m.p90),
            ms(m.cpu_median), ms(m.median / m.pool_size), _speedup(literal, m.median),
            _speedup(montecarlo, m.median),
        )
    t.add_row(
        "paper", str(HEADLINE_K), str(PAPER_QUERIES), f"{PAPER_MS:.0f}+-{PAPER_SD_MS:.0f}", "-",
        "-", "-", ms(PAPER_MS / PAPER_QUERIES), _speedup(literal, PAPER_MS),
        _speedup(montecarlo, PAPER_MS), style="dim", end_section=bool(growth),
    )
    for m in growth:
        t.add_row(m.engine, str(m.k), str(m.pool_size), ms(m.median), ms(m.min),
                      ms(m.p90), ms(m.cpu_median), ms(m.median / m.pool_size), "-", "-")
    return t


def bench_record(
    results: list[Measurement], config: BenchConfig, started: datetime, load_before
) -> dict:
    """The bench.json object: flat measurement keys plus "meta"."""
    from importlib.metadata import version

    from threadpoolctl import threadpool_info

    record: dict = {}
    for m in results:
        key = f"selection_ms.{m.engine}.{m.k}"
        record[f"{key}.median"] = m.median
        record[f"{key}.min"] = m.min
        record[f"{key}.p90"] = m.p90
        record[f"{key}.runs"] = [float(x) for x in m.runs_ms]
        record[f"{key}.cpu_median"] = m.cpu_median
        record[f"pool_size.{m.k}"] = m.pool_size
    record["meta"] = {
        "date": started.isoformat(timespec="seconds"),
        **machine(),
        "numpy": version("numpy"),
        "scipy": version("scipy"),
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "N": config.n_samples,
        "criterion": config.criterion,
        "repeats": dict(config.repeats),
        "warmup_calls": 1,
        "seed": config.seed,
        "blas_threads_limit": config.blas_threads,
        "blas": [
            {k: lib.get(k) for k in ("internal_api", "version", "num_threads", "architecture")}
            for lib in threadpool_info() if lib.get("user_api") == "blas"
        ],
        "engines": list(config.engines),
        "ks": list(config.ks),
        "pool": f"step s > 1: previous action {PREVIOUS}, current action {CURRENT}",
        "model": "TaskModel.from_prior(Task.synthetic(K)); rng = default_rng(seed);"
                 " start += rng.integers(0, 4, K); transitions += rng.integers(0, 4, (K, K))",
        "timer": "time.perf_counter, garbage collector paused; engine set-up not timed",
        "setup_ms": {f"{m.engine}.{m.k}": m.setup_ms for m in results},
        "paper": {"ms": PAPER_MS, "sd_ms": PAPER_SD_MS, "queries": PAPER_QUERIES,
                  "note": "Matlab, i7 laptop (Racca & Kyrki, HRI 2018)"},
    }
    return record


def write_plot(path: Path, results: list[Measurement], config: BenchConfig) -> None:
    """Median selection time against K (log y): the exact engine's curve, others as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    try:
        styles = {"exact": ("o-", "C0"), "montecarlo": ("s--", "C1"), "literal": ("D", "C3")}
        for engine in ("exact", "montecarlo"):
            series = sorted((m for m in results if m.engine == engine), key=lambda m: m.k)
            if engine == "exact" or len(series) > 1:
                fmt, color = styles[engine]
                ax.plot([m.k for m in series], [m.median for m in series], fmt, color=color,
                        label=f"{engine} (median)")
        for engine in ("montecarlo", "literal"):
            m = _headline(results, engine)
            grown = sum(r.engine == engine for r in results) > 1
            if m is not None and not grown:
                ax.plot([m.k], [m.median], styles[engine][0][0], color=styles[engine][1],
                        markersize=9, label=f"{engine}, K = 9 ({ms(m.median)} ms)")
        ax.errorbar([HEADLINE_K], [PAPER_MS], yerr=[PAPER_SD_MS], fmt="*", color="0.4",
                    markersize=11, capsize=3,
                    label=f"paper, K = 9, {PAPER_QUERIES} queries (Matlab)")
        ax.set_yscale("log")
        ax.set_xlabel("K (actions)")
        ax.set_ylabel("one question selection, median (ms)")
        ax.set_title(f"Scoring the in-context pool ({config.criterion},"
                     f" N = {config.n_samples:,})")
        ax.set_xticks(sorted({m.k for m in results}))
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
        fig.tight_layout()
        write_atomically(path, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started, load_before = datetime.now(UTC), load_average()
    results = run_bench(config, quiet=args.quiet)
    if not args.quiet:
        show(render_table(results, config))
    json_path, plot_path = out / JSON_NAME, out / PLOT_NAME
    write_json(json_path, bench_record(results, config, started, load_before))
    write_plot(plot_path, results, config)
    print(f"wrote {json_path}")
    print(f"wrote {plot_path}")
    return 0

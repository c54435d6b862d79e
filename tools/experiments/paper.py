"""The simulation's results set against the paper (Racca & Kyrki, HRI 2018): the curves
summarised per learner, the paper's claims checked, the tables and Figure 3's plot.

`taskpref simulate` (tools/experiments/simulate.py) runs the sessions and hands them here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table
from taskpref.services.sim import ExperimentResult, User
from taskpref.services.sim.odd import ODD_KINDS
from taskpref.tools.experiments.simulate import LEARNERS, Options
from taskpref.tools.report.output import write_atomically

__all__ = ["PAPER", "check_claims", "plot", "print_report", "summarise", "tau_report",
           "versus_passive"]

CHECKPOINTS = (1, 5, 10, 12, 20)  # demonstrations tabulated (those <= --demos)

# method §7, read off the paper's Figure 3 and text.
PAPER = {
    "kl_after_first": [6.0, 7.0],
    "kl": {
        "10": {"A": 0.7, "T": 0.9, "P": 1.8, "R": 2.4},
        "20": {"A": 0.4, "T": 0.8, "P": 1.05, "R": 1.7},
    },
    "active_at_5_matches_passive_at": 12,
    "threshold_fewer_questions_than_active": {"1-10": 0.59, "11-20": 0.96},
    "tau": -0.29,
    "users": 4,
    "sessions_per_user": 1,
}

# Paper-like styles (A and R blue, P and T salmon), made distinguishable by shade and dash.
STYLE = {
    "A": ("#1f3a93", "-"),
    "R": ("#5b8def", "--"),
    "P": ("#e8604c", "-"),
    "T": ("#a8322d", ":"),
    "A-MI": ("#2e8b57", "-"),
    "T-MI": ("#7cc47f", ":"),
}


# -- summarising ----------------------------------------------------------------------------


def summarise(results: list[ExperimentResult], users: list[User]) -> dict[str, Any]:
    """Per learner: curves over all user x seed sessions, and per user."""
    summary = {}
    for result in results:
        labels = dict.fromkeys(s.strategy for s in result.sessions)  # ordered, unique
        for label in labels:
            c = _lists(result.curves(label))
            q = np.asarray(c["questions_mean"])
            runs = result.of(label)
            seeds = sorted({r.seed for r in runs})
            per_seed = np.array([np.mean([r.kl for r in runs if r.seed == seed], axis=0)
                                 for seed in seeds])
            odd = {k: sum(r.odd[k] for r in runs if r.odd) for k in ("asked", "odd", *ODD_KINDS)}
            kinds: dict[str, int] = {}
            for r in runs:
                for k, n in r.kinds.items():
                    kinds[k] = kinds.get(k, 0) + n
            summary[label] = {
                **c,
                "kl_seed_sd": [float(x) for x in per_seed.std(0)],
                "odd": odd,
                "kinds": dict(sorted(kinds.items())),
                "sessions": len(runs),
                "questions_total_mean": float(q.sum()),
                "questions_1_10_mean": float(q[:10].sum()),
                "questions_11_20_mean": float(q[10:20].sum()) if len(q) > 10 else None,
                "per_user": {u.name: _lists(result.curves(label, u.name)) for u in users},
            }
    return summary


def _lists(curves: dict[str, np.ndarray]) -> dict[str, list[float]]:
    return {k: [float(x) for x in v] for k, v in curves.items()}


def tau_report(results: list[ExperimentResult]) -> dict[str, Any]:
    """tau (and tau_mi) used, and where each came from."""
    out: dict[str, Any] = {}
    for result, key in zip(results, ("tau", "tau_mi"), strict=False):
        cfg = result.config
        if key == "tau_mi" and cfg.criterion != "mutual_information":
            continue
        out[key] = result.tau
        a = "A-MI" if key == "tau_mi" else "A"
        if "T" not in cfg.strategies:
            out[key + "_source"] = "not used (no learner T)"
        elif cfg.tau is not None:
            out[key + "_source"] = ("fixed by --tau" if key == "tau"
                                    else "fixed by --tau, applied as is to the -I score")
        elif cfg.tau_quantile is not None:
            per_task = " per task" if isinstance(result.tau, dict) else ""
            out[key + "_source"] = (f"calibrated{per_task}: the {cfg.tau_quantile:g}-quantile of"
                                    f" the scores of {a}'s questions")
        elif isinstance(result.tau, dict):
            out[key + "_source"] = (f"calibrated per task: {cfg.tau_fraction:g} x the best score"
                                    f" of {a}'s questions on that task, as the paper did")
        else:
            best = result.tau / cfg.tau_fraction
            out[key + "_source"] = (f"calibrated: {cfg.tau_fraction:g} x the best score of "
                                    f"{a}'s questions ({best:.4f}), as the paper did")
    return out


# -- the paper's claims ---------------------------------------------------------------------


def check_claims(summary: dict[str, Any], demos: int) -> dict[str, dict[str, Any]]:
    """Each of the paper's claims against our numbers; holds None when it cannot be checked."""
    claims = [
        _claim_fast_as_passive(summary, demos),
        _claim_threshold_savings(summary, demos),
        _claim_random_worst(summary, demos),
        _claim_below_passive(summary, demos),
        _claim_threshold_halves(summary),
    ]
    return {c.pop("name"): c for c in claims}


def _kl(summary, learner: str, demo: int) -> float:
    return summary[learner]["kl_mean"][demo - 1]


def _fewer(summary, key: str) -> float | None:
    """1 - Q_T / Q_A for the given question total; None when A asked nothing."""
    a, t = summary["A"][key], summary["T"][key]
    return None if a is None or t is None or a == 0 else 1.0 - t / a


def _missing(name: str, text: str, needed: Sequence[str], summary, demos, min_demos=1):
    lacking = [s for s in needed if s not in summary]
    if lacking or demos < min_demos:
        why = (f"needs learners {', '.join(lacking)}" if lacking
               else f"needs at least {min_demos} demonstrations")
        return {"name": name, "claim": text, "holds": None, "line": why}
    return None


def _claim_fast_as_passive(summary, demos):
    name, text = "a", "A and T after 5 demonstrations match P after 12"
    if skip := _missing(name, text, ("A", "T", "P"), summary, demos, 12):
        return skip
    a5, t5, p12 = _kl(summary, "A", 5), _kl(summary, "T", 5), _kl(summary, "P", 12)
    return {"name": name, "claim": text, "holds": bool(a5 <= p12 and t5 <= p12),
            "A_kl_5": a5, "T_kl_5": t5, "P_kl_12": p12,
            "line": f"KL A(5) = {a5:.2f}, T(5) = {t5:.2f}, P(12) = {p12:.2f} "
                    "(match: KL(5) <= P(12))"}


def _claim_threshold_savings(summary, demos):
    name, text = "b", "T asks 59% fewer questions than A in demos 1-10 and 96% fewer in 11-20"
    if skip := _missing(name, text, ("A", "T"), summary, demos, 11):
        return skip
    first, second = _fewer(summary, "questions_1_10_mean"), _fewer(summary, "questions_11_20_mean")
    paper = PAPER["threshold_fewer_questions_than_active"]
    holds = (first is not None and second is not None
             and first >= paper["1-10"] and second >= paper["11-20"])
    return {"name": name, "claim": text, "holds": holds,
            "fewer_1_10": first, "fewer_11_20": second,
            "line": f"T asks {_pct(first)} fewer in 1-10, {_pct(second)} fewer in 11-20 "
                    "(holds if at least the paper's savings in both)"}


def _claim_random_worst(summary, demos):
    name, text = "c", "R is the worst learner (highest mean KL at the last demonstration)"
    if skip := _missing(name, text, ("R",), summary, demos):
        return skip
    present = [s for s in LEARNERS if s in summary]
    ranking = sorted(present, key=lambda s: _kl(summary, s, demos))
    return {"name": name, "claim": text,
            "holds": len(present) > 1 and ranking[-1] == "R",
            "ranking": {s: _kl(summary, s, demos) for s in ranking},
            "line": f"at demo {demos}: "
                    + " < ".join(f"{s} {_kl(summary, s, demos):.2f}" for s in ranking)}


def _claim_below_passive(summary, demos):
    name, text = "d", "A and T below P at every demonstration from the second on"
    if skip := _missing(name, text, ("A", "T", "P"), summary, demos, 2):
        return skip
    failure = next(
        ((s, d) for d in range(2, demos + 1) for s in ("A", "T")
         if _kl(summary, s, d) >= _kl(summary, "P", d)),
        None,
    )
    if failure is None:
        return {"name": name, "claim": text, "holds": True, "first_failure": None,
                "line": f"below P at every demonstration 2-{demos}"}
    s, d = failure
    return {"name": name, "claim": text, "holds": False,
            "first_failure": {"learner": s, "demo": d, "kl": _kl(summary, s, d),
                              "P_kl": _kl(summary, "P", d)},
            "line": f"first fails at demo {d}: {s} {_kl(summary, s, d):.2f} "
                    f">= P {_kl(summary, 'P', d):.2f}"}


def _claim_threshold_halves(summary):
    name, text = "e", "T asks at least 50% fewer questions than A over all demonstrations"
    if skip := _missing(name, text, ("A", "T"), summary, 1):
        return skip
    fewer = _fewer(summary, "questions_total_mean")
    a, t = summary["A"]["questions_total_mean"], summary["T"]["questions_total_mean"]
    return {"name": name, "claim": text, "holds": fewer is not None and fewer >= 0.5,
            "fewer": fewer, "A_questions": a, "T_questions": t,
            "line": f"per session A asks {a:.1f}, T {t:.1f}: {_pct(fewer)} fewer"}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}%"


# -- reporting ------------------------------------------------------------------------------


def _print_predictions(summary, checkpoints: list[int], console: Console) -> None:
    """The measure that needs no ground truth: how often each action was foreseen."""
    if not all("hit_rate_mean" in s for s in summary.values()):
        return
    console.print("Prediction of each action before it is counted: hit rate in demonstration d"
                  " (log-loss in nats), mean over the sessions", soft_wrap=True)
    table = Table()
    table.add_column("learner")
    for d in checkpoints:
        table.add_column(f"hit@{d}", justify="right")
    for label, s in summary.items():
        table.add_row(label, *(f"{s['hit_rate_mean'][d - 1]:.2f} ({s['log_loss_mean'][d - 1]:.2f})"
                               for d in checkpoints))
    console.print(table)


def print_report(summary, claims, taus, opts: Options, console: Console) -> None:
    demos = opts.config.demonstrations
    checkpoints = [d for d in CHECKPOINTS if d <= demos]
    n_users = sum(len(w.users) for w in opts.worlds)
    console.print(f"KL(truth || learner) after demonstration d, mean ± sd over "
                  f"{_n(len(opts.config.seeds), 'seed')} x {_n(n_users, 'user')}; "
                  "Q = questions asked per session in those demonstrations; dim rows: the paper",
                  soft_wrap=True)
    table = Table()
    table.add_column("learner")
    for d in checkpoints:
        table.add_column(f"KL@{d}", justify="right")
    table.add_column(f"Q 1-{min(demos, 10)}", justify="right")
    if demos > 10:
        table.add_column(f"Q 11-{min(demos, 20)}", justify="right")
    for label, s in summary.items():
        row = [label] + [f"{s['kl_mean'][d - 1]:.2f} ± {s['kl_sd'][d - 1]:.2f}"
                         for d in checkpoints]
        row.append(f"{s['questions_1_10_mean']:.1f}")
        if demos > 10:
            row.append(f"{s['questions_11_20_mean']:.1f}")
        table.add_row(*row)
        if label in LEARNERS:
            table.add_row(*_paper_row(label, checkpoints, demos), style="dim")
    console.print(table)
    _print_predictions(summary, checkpoints, console)
    print_held_out(summary, demos, console)
    print_effort(summary, demos, console)

    for key in ("tau", "tau_mi"):
        if key in taus:
            value = _tau_text(taus[key])
            console.print(f"{key} = {value}: {taus[key + '_source']}"
                          + (f" (paper: {PAPER['tau']})" if key == "tau" else ""), soft_wrap=True)
    console.print("The paper's claims against ours:")
    for name, c in claims.items():
        verdict = {True: "holds", False: "does not hold", None: "not checked"}[c["holds"]]
        colour = {True: "green", False: "red", None: "yellow"}[c["holds"]]
        console.print(f"  ({name}) {c['claim']}: {c['line']} -> [{colour}]{verdict}[/]",
                      soft_wrap=True)


def _tau_text(tau) -> str:
    if isinstance(tau, dict):
        return ", ".join(f"{name} {_tau_text(t)}" for name, t in tau.items())
    return "none" if tau is None else f"{tau:.4f}"


def print_held_out(summary, demos: int, console: Console) -> None:
    """Held-out log-loss, and how soon each learner reaches P's last KL and log-loss."""
    checkpoints = [d for d in CHECKPOINTS if d <= demos]
    console.print("LL = mean -log p(next action) in nats on held-out demonstrations (people "
                  "left out of what the learners see and of the teacher's truth); 'reaches "
                  f"P@{demos}': first demonstration at which the learner's mean is at most P's "
                  f"at {demos}; 'worse than P': demonstrations with a higher mean than P's",
                  soft_wrap=True)
    table = Table()
    table.add_column("learner")
    for d in checkpoints:
        table.add_column(f"LL@{d}", justify="right")
    for name in ("KL", "LL"):
        table.add_column(f"{name} reaches P@{demos}", justify="right")
        table.add_column(f"{name} worse than P", justify="right")
    for label, s in summary.items():
        row = [label] + [f"{s['held_out_log_loss_mean'][d - 1]:.3f}" for d in checkpoints]
        for key in ("kl_mean", "held_out_log_loss_mean"):
            r = s.get("versus_passive", {}).get(key)
            row += ["-", "-"] if r is None else [
                "never" if r["reaches"] is None else str(r["reaches"]), str(len(r["worse"]))]
        table.add_row(*row)
    console.print(table)


def print_effort(summary, demos: int, console: Console) -> None:
    """Teaching time, the learners against P at equal time, the odd questions, the mix."""
    if not all("seconds_mean" in s for s in summary.values()):
        return
    console.print("Teaching time: each action demonstrated and each answer at the seconds of "
                  "docs/learning.md; 'worse at equal time': demonstrations after which the "
                  "learner is above P at P's time; odd: share of the questions asked that "
                  "repeat, name a done action, offer only implausible moves or are answered "
                  "with a denial", soft_wrap=True)
    table = Table()
    for col in ("learner", "Q/demo", f"minutes@{demos}", "KL worse at equal time",
                "LL worse at equal time", "odd", "repeat / done / implausible / denial"):
        table.add_column(col, justify="left" if col == "learner" else "right")
    for label, s in summary.items():
        vs = s.get("versus_passive", {})
        cells = []
        for key in ("kl_mean", "held_out_log_loss_mean"):
            worse = vs.get(key, {}).get("worse_at_equal_time")
            cells.append("-" if worse is None else str(len(worse)))
        odd = s.get("odd", {})
        table.add_row(label, f"{np.mean(s['questions_mean']):.1f}",
                      f"{s['seconds_mean'][-1] / 60:.1f}", *cells, _share(odd, "odd"),
                      " / ".join(_share(odd, k) for k in ODD_KINDS))
    console.print(table)
    for label, s in summary.items():
        if s.get("kinds"):
            console.print(f"  {label} asked: " + ", ".join(f"{k} {n}" for k, n in
                                                          s["kinds"].items()), soft_wrap=True)


def _share(odd: dict[str, int], kind: str) -> str:
    return f"{100 * odd[kind] / odd['asked']:.1f}%" if odd.get("asked") else "-"


def versus_passive(summary: dict[str, Any]) -> None:
    """Add to every learner where it reaches P's last value and where it is worse than P."""
    if "P" not in summary:
        return
    for label, s in summary.items():
        if label == "P":
            continue
        s["versus_passive"] = {}
        for key in ("kl_mean", "held_out_log_loss_mean"):
            mine, passive = np.asarray(s[key]), np.asarray(summary["P"][key])
            reached = np.flatnonzero(mine <= passive[-1])
            s["versus_passive"][key] = {
                "reaches": int(reached[0]) + 1 if reached.size else None,
                "worse": [int(d) + 1 for d in np.flatnonzero(mine > passive)],
                "worse_at_equal_time": _worse_at_equal_time(s, summary["P"], key),
            }


def _worse_at_equal_time(s, passive, key: str) -> list[int] | None:
    """Demonstrations after which the learner's mean is above P's at the same teaching time
    (P's curve interpolated in time; only where P's 20 demonstrations reach that time)."""
    if "seconds_mean" not in s or "seconds_mean" not in passive:
        return None
    t, tp = np.asarray(s["seconds_mean"]), np.asarray(passive["seconds_mean"])
    at_time = np.interp(t, tp, np.asarray(passive[key]))
    worse = (np.asarray(s[key]) > at_time) & (t <= tp[-1])
    return [int(d) + 1 for d in np.flatnonzero(worse)]


def _paper_row(learner: str, checkpoints: Sequence[int], demos: int) -> list[str]:
    lo, hi = PAPER["kl_after_first"]
    cells = []
    for d in checkpoints:
        if d == 1:
            cells.append(f"{lo:g}-{hi:g}")
        else:
            cells.append(f"{PAPER['kl'][str(d)][learner]:g}" if str(d) in PAPER["kl"] else "")
    saving = PAPER["threshold_fewer_questions_than_active"]
    is_t = learner == "T"
    cells.append(f"-{100 * saving['1-10']:.0f}% vs A" if is_t else ("0" if learner == "P" else ""))
    if demos > 10:
        cells.append(f"-{100 * saving['11-20']:.0f}% vs A" if is_t
                     else ("0" if learner == "P" else ""))
    return ["  paper", *cells]


# -- files ----------------------------------------------------------------------------------


def plot(path: Path, summary: dict[str, Any], opts: Options) -> Path:
    """Figure 3's style: KL curves with a 1-sd band, and questions per demonstration."""
    import matplotlib

    matplotlib.use("Agg")  # here, not at import: importing this module must not switch backends
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    cfg = opts.config
    x = np.arange(1, cfg.demonstrations + 1)
    sessions = len(cfg.seeds) * sum(len(w.users) for w in opts.worlds)
    fig, (ax_kl, ax_ll, ax_q) = plt.subplots(1, 3, figsize=(16, 4.8),
                                             gridspec_kw={"width_ratios": [3, 2, 2]})
    for label, s in summary.items():
        colour, dash = STYLE.get(label, ("grey", "-"))
        mean, sd = np.asarray(s["kl_mean"]), np.asarray(s["kl_sd"])
        ax_kl.plot(x, mean, dash, color=colour, lw=2, label=_learner_name(label))
        # KL is never negative, so the band stops at 0.
        ax_kl.fill_between(x, np.maximum(mean - sd, 0), mean + sd, color=colour, alpha=0.15,
                           lw=0)
        ax_ll.plot(x, s["held_out_log_loss_mean"], dash, color=colour, lw=2, label=label)
        ax_q.plot(x, s["questions_mean"], dash, color=colour, lw=2, marker="o", ms=3,
                  label=label)
    ax_ll.set_xlabel("Number of demonstrations")
    ax_ll.set_ylabel("held-out log-loss of the next action (nats)\nmean over sessions")
    ax_ll.legend(frameon=False)
    ax_kl.set_xlabel("Number of demonstrations")
    ax_kl.set_ylabel(r"KL($\theta_{\mathrm{ground\ truth}}\,\|\,\theta_{\mathrm{learner}}$)"
                     f"\nmean, band = 1 sd over {sessions} user x seed sessions")
    ax_kl.set_ylim(bottom=0)
    ax_kl.legend(frameon=False)
    ax_q.set_xlabel("Number of demonstrations")
    ax_q.set_ylabel("questions asked in the demonstration\n(mean over sessions)")
    ax_q.set_ylim(bottom=0)
    ax_q.legend(frameon=False, ncol=2, loc="center right")
    for ax in (ax_kl, ax_ll, ax_q):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    users = ", ".join(sorted(summary[next(iter(summary))]["per_user"]))
    fig.suptitle(f"{cfg.engine} engine, criterion {opts.raw['criterion']}, "
                 f"{_n(len(cfg.seeds), 'seed')} x "
                 f"{_n(sum(len(w.users) for w in opts.worlds), 'user')} ({users})")
    fig.tight_layout()
    try:
        write_atomically(path, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)
    return path


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _learner_name(label: str) -> str:
    base = {"P": "Passive", "A": "Active", "R": "Random", "T": "Threshold"}[label[0]]
    return f"{base} Learner ({label})"

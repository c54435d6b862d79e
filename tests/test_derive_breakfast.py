"""tools/dev/derive_breakfast.py on a small git repository laid out like the Breakfast one."""

import subprocess

import pytest
from taskpref.schemas.files import load_task, load_user
from taskpref.tools.dev import derive_breakfast

XML = """<MotionLabeling author="x" motionFile="y">
<Limb name="whole_body">
{labels}
</Limb>
</MotionLabeling>
"""


def labels(*names):
    return XML.format(labels="\n".join(
        f'<MotionLabel name="{n}" startPoint="{i}" endPoint="{i + 1}"/>'
        for i, n in enumerate(names)))


def make_repo(path, files):
    for name, text in files.items():
        f = path / name
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(text)
    git = ["git", "-C", str(path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(path)], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-qm", "data"], check=True)
    return subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()


def breakfast_files(tea_p04_webcam=("SIL", "add_teabag", "pour_water", "SIL")):
    seg = "demo_breakfast/segmentation"
    files = {}
    for activity in derive_breakfast.ACTIVITIES:
        files[f"{seg}/{activity}/P03_cam01_P03_{activity}.xml"] = labels("SIL", "take_cup", "SIL")
    files[f"{seg}/tea/P04_cam01_P04_tea.xml"] = labels("SIL", "add_teabag", "pour_water", "SIL")
    files[f"{seg}/tea/P04_webcam01_P04_tea.xml"] = labels(*tea_p04_webcam)
    files[f"{seg}/juice/P03_cam01_P03_juice.xml"] = labels("SIL", "squeeze", "SIL")
    return files


def test_orders_per_person_without_background(tmp_path):
    commit = make_repo(tmp_path / "repo", breakfast_files())
    out = tmp_path / "out"
    assert derive_breakfast.main([str(tmp_path / "repo"), "--out", str(out)]) == 0
    assert sorted(p.stem for p in out.glob("*.toml")) == sorted(derive_breakfast.ACTIVITIES)
    task = load_task(derive_breakfast.DEFAULT_OUT.parent.parent / "tasks" / "breakfast"
                     / "tea.toml")
    user = load_user(out / "tea.toml", task)
    assert user.people == ("P03", "P04")
    assert user.orders == (("take_cup",), ("add_teabag", "pour_water"))
    provenance = dict(user.provenance)
    assert provenance["commit"] == commit
    assert provenance["folder"] == "demo_breakfast/segmentation/tea/"


def test_cameras_that_disagree_are_an_error(tmp_path, capsys):
    make_repo(tmp_path / "repo", breakfast_files(("SIL", "pour_water", "add_teabag")))
    assert derive_breakfast.main([str(tmp_path / "repo"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "tea P04" in err and "disagree" in err


def test_not_a_segmentation_file_is_named():
    with pytest.raises(ValueError, match="x.xml"):
        derive_breakfast.labelled_actions("<MotionLabeling><Limb>", "x.xml")

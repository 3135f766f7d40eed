"""No command deletes or overwrites files it did not write.

Each test builds its own hostile situation in ``tmp_path`` -- a thesis in the output folder, a database that
``make-data`` adds to, a finished run, a tampered marker -- and checks that every file the command does not
own is byte-identical afterwards, that the refusal is one line naming ``--force`` (exit code 2), and that
``--force`` replaces only the command's own files.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest

from pcm_lite import outputs
from pcm_lite.cli import main as cli
from pcm_lite.data.scenarionet import ScenarioExistsError, read_dataset_summary, write_dataset
from pcm_lite.outputs import MARKER, MarkerError, OutputFolderError
from pcm_lite.paths import sample_dir
from pcm_lite.training.loop import RUN_FILES

THESIS = b"\\chapter{Results} months of work\n"


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Feature caches (and the site's) go to a temporary folder, not the repo's .cache."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("PCM_LITE_THREADS", "1")


def run_main(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def refusal(code: int, err: str, command: str) -> str:
    """The one error line of a refusal: exit code 2, no traceback, the standard form, naming --force."""
    lines = [ln for ln in err.split("\n") if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"pcm-lite {command}: error: ") and " -- " in lines[0], lines[0]
    assert "--force" in lines[0], lines[0]
    return lines[0]


def snapshot(folder: Path, skip: set[str] = frozenset()) -> dict[str, str]:
    """sha256 of every file under ``folder`` (relative POSIX path -> hash), except the names in ``skip``."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in skip}


def thesis_folder(tmp_path: Path, name: str = "thesis") -> Path:
    folder = tmp_path / name
    (folder / "figures").mkdir(parents=True)
    (folder / "thesis.tex").write_bytes(THESIS)
    (folder / "figures" / "plot.png").write_bytes(b"\x89PNG not really")
    return folder


# ------------------------------------------------------------------------------------------------------------
# the marker and the folder rules
# ------------------------------------------------------------------------------------------------------------
def test_claim_output_rules(tmp_path):
    new = outputs.claim_output(tmp_path / "a" / "b", "make-data")
    assert new.fresh and json.loads((tmp_path / "a" / "b" / MARKER).read_text())["command"] == "make-data"
    (tmp_path / "a" / "b" / "x.pkl").write_bytes(b"1")
    assert outputs.claim_output(tmp_path / "a" / "b", "make-data").state == "ours"
    with pytest.raises(OutputFolderError, match="made by pcm-lite make-data, not by pcm-lite train") as e:
        outputs.claim_output(tmp_path / "a" / "b", "train")
    assert "--force" in e.value.hint
    (tmp_path / "empty").mkdir()
    assert outputs.claim_output(tmp_path / "empty", "train").fresh
    thesis = thesis_folder(tmp_path)
    before = snapshot(thesis)
    with pytest.raises(OutputFolderError,
                       match=r"not empty \(it holds figures, thesis.tex\) and was not made by pcm-lite"):
        outputs.claim_output(thesis, "train")
    assert not (thesis / MARKER).exists()
    assert outputs.claim_output(thesis, "train", force=True).state == "forced"
    assert snapshot(thesis, {MARKER}) == before
    (tmp_path / "file").write_bytes(b"keep")
    with pytest.raises(OutputFolderError, match="is a file, not a folder"):
        outputs.claim_output(tmp_path / "file", "train", force=True)
    assert (tmp_path / "file").read_bytes() == b"keep"


@pytest.mark.parametrize("rel", ["../../outside.txt", "/etc/passwd", "a/../../x", "./a", "a//b", "", 3,
                                 "C:\\x", "~/x"])
def test_a_marker_path_must_be_plain_and_inside(tmp_path, rel):
    with pytest.raises(MarkerError):
        outputs.inside(tmp_path, rel)


def test_a_tampered_marker_never_makes_a_command_delete_outside(tmp_path, monkeypatch, capsys):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "victim.txt").write_bytes(THESIS)
    site_dir = tmp_path / "deep" / "site"
    site_dir.mkdir(parents=True)
    (site_dir / "index.html").write_text("old")
    (site_dir / "escape").symlink_to(outside)
    for files in (["../../outside/victim.txt", "index.html"], ["escape/victim.txt"], ["/abs/victim.txt"]):
        (site_dir / MARKER).write_text(json.dumps({"format": outputs.MARKER_FORMAT, "command": "course site",
                                                   "files": files, "dirs": ["escape"]}))
        with pytest.raises(MarkerError, match="lists"):
            outputs.read_marker(site_dir)
        # not trusted: refused as someone else's folder, and with --force nothing is deleted
        code, _, err = run_main(capsys, "course", "site", "--out", site_dir, "--only", "00")
        assert "marker cannot be trusted" in refusal(code, err, "course")
        fake_sphinx(monkeypatch)
        code, out, err = run_main(capsys, "course", "site", "--out", site_dir, "--only", "00", "--force")
        assert code == 0, err
        assert (outside / "victim.txt").read_bytes() == THESIS
    # remove_recorded checks every path again when it deletes: a link planted later leads nowhere
    assert outputs.remove_recorded(site_dir, ["escape/victim.txt", "../outside/victim.txt"], ["escape"]) == 0
    assert (outside / "victim.txt").read_bytes() == THESIS and (site_dir / "escape").is_symlink()


# ------------------------------------------------------------------------------------------------------------
# course site
# ------------------------------------------------------------------------------------------------------------
def fake_sphinx(monkeypatch, pages: tuple[str, ...] = ("index.html", "notebooks/00_overview.html",
                                                        "_static/site.css")) -> None:
    """``build_site`` without Sphinx or papermill: the notebooks count as executed, the HTML is ``pages``."""
    from pcm_lite.course import site

    def build_main(args):
        html = Path(args[1])
        for rel in pages:
            (html / rel).parent.mkdir(parents=True, exist_ok=True)
            (html / rel).write_text(f"<html>{rel} {pages}</html>")
        return 0

    monkeypatch.setattr(site, "build_main", build_main)
    monkeypatch.setattr(site, "executed_notebook", lambda src, cache, fp, timeout=0: (Path(src), True))
    shutil.rmtree(Path(os.environ["PCM_LITE_CACHE"]) / "site", ignore_errors=True)  # a fresh build tree


def test_course_site_refuses_a_folder_it_did_not_make(tmp_path, capsys, monkeypatch):
    thesis = thesis_folder(tmp_path)
    before = snapshot(thesis)
    code, _, err = run_main(capsys, "course", "site", "--out", thesis, "--only", "00")
    line = refusal(code, err, "course")
    assert str(thesis) in line and "not made by pcm-lite" in line
    assert snapshot(thesis) == before and not (thesis / MARKER).exists()
    # --force: the site is copied over the folder; the thesis and its figures stay as they were
    fake_sphinx(monkeypatch)
    code, out, err = run_main(capsys, "course", "site", "--out", thesis, "--only", "00", "--force")
    assert code == 0, err
    assert (thesis / "index.html").is_file() and snapshot(thesis)["thesis.tex"] == before["thesis.tex"]
    assert {k: v for k, v in snapshot(thesis).items() if k in before} == before
    site_files = ("_static/site.css", "index.html", "notebooks/00_overview.html")
    assert outputs.read_marker(thesis).files == site_files


def test_course_site_rebuild_deletes_only_its_previous_build(tmp_path, capsys, monkeypatch):
    out = tmp_path / "site"
    fake_sphinx(monkeypatch)
    assert run_main(capsys, "course", "site", "--out", out, "--only", "00")[0] == 0
    (out / "notebooks" / "my_notes.md").write_text("mine")  # the user's files, among the site's
    (out / "thesis.tex").write_bytes(THESIS)
    mine = snapshot(out, {MARKER, "index.html", "00_overview.html", "site.css"})
    fake_sphinx(monkeypatch, pages=("index.html", "lessons/00.html"))  # the next build has other pages
    code, _, err = run_main(capsys, "course", "site", "--out", out, "--only", "00")
    assert code == 0, err
    assert not (out / "notebooks" / "00_overview.html").exists()  # the previous build's page: gone
    assert not (out / "_static").exists()  # a folder the previous build made, left empty: gone
    assert (out / "notebooks").is_dir()  # still holds the user's file
    assert (out / "lessons" / "00.html").is_file() and "lessons/00.html" in (out / "index.html").read_text()
    assert snapshot(out, {MARKER, "index.html", "00.html"}) == mine
    marker = outputs.read_marker(out)
    assert marker.files == ("index.html", "lessons/00.html") and marker.dirs == ("lessons",)


def test_course_site_does_not_write_through_a_symlink(tmp_path, monkeypatch, capsys):
    outside = tmp_path / "outside.html"
    outside.write_bytes(THESIS)
    out = tmp_path / "site"
    out.mkdir()
    (out / "index.html").symlink_to(outside)
    fake_sphinx(monkeypatch)
    code, _, err = run_main(capsys, "course", "site", "--out", out, "--only", "00", "--force")
    assert code == 0, err
    assert outside.read_bytes() == THESIS and not (out / "index.html").is_symlink()


# ------------------------------------------------------------------------------------------------------------
# make-data
# ------------------------------------------------------------------------------------------------------------
def listed(db: Path) -> list[str]:
    return read_dataset_summary(db)[1]


def test_make_data_adds_to_a_database_it_made(tmp_path, capsys):
    db = tmp_path / "db"
    assert run_main(capsys, "make-data", "--city", "gridtown", "--n", "9", "--seed", "0", "--out", db,
                    "--no-progress")[0] == 0
    nine = snapshot(db, {"dataset_summary.pkl", "dataset_mapping.pkl", MARKER})
    assert len(nine) == 9 and len(listed(db)) == 9
    code, out, err = run_main(capsys, "make-data", "--city", "gridtown", "--n", "3", "--seed", "1", "--out",
                              db, "--no-progress")
    assert code == 0, err
    names = listed(db)
    assert len(names) == 12 and set(nine) <= set(names)  # the summary lists the old and the new files
    now = snapshot(db, {"dataset_summary.pkl", "dataset_mapping.pkl", MARKER})
    assert {k: now[k] for k in nine} == nine and len(now) == 12
    assert set(read_dataset_summary(db)[2].values()) == {""}
    # the same seed again: the first file name exists -- refused, nothing written
    again = ["make-data", "--city", "gridtown", "--n", "10", "--seed", "0", "--out", db, "--no-progress"]
    code, _, err = run_main(capsys, *again)
    line = refusal(code, err, "make-data")
    assert "already holds the scenario file sd_pcm-synthetic_v0.1_gridtown-0-000000.pkl" in line
    assert listed(db) == names
    assert snapshot(db, {"dataset_summary.pkl", "dataset_mapping.pkl", MARKER}) == now
    # --force overwrites those files (the same bytes here: the same seed) and adds the tenth
    code, _, err = run_main(capsys, *again, "--force")
    assert code == 0, err
    assert len(listed(db)) == 13 and len(list(db.glob("sd_*.pkl"))) == 13


def test_write_dataset_add_lists_everything_on_disk_when_it_refuses(tmp_path, tiny_raw_scenario):
    db = tmp_path / "db"
    write_dataset(db, [tiny_raw_scenario(i) for i in range(3)])
    old = snapshot(db, {"dataset_summary.pkl", "dataset_mapping.pkl"})
    with pytest.raises(ScenarioExistsError, match="2 new scenario"):
        write_dataset(db, [tiny_raw_scenario(5), tiny_raw_scenario(6), tiny_raw_scenario(1)], add=True)
    on_disk = sorted(p.name for p in db.glob("sd_*.pkl"))
    assert sorted(listed(db)) == on_disk and len(on_disk) == 5
    assert {k: v for k, v in snapshot(db).items() if k in old} == old  # the existing file was not written


def test_make_data_refuses_a_folder_it_did_not_make_and_force_adds(tmp_path, capsys, tiny_raw_scenario):
    thesis = thesis_folder(tmp_path)
    before = snapshot(thesis)
    code, _, err = run_main(capsys, "make-data", "--city", "gridtown", "--n", "2", "--out", thesis,
                            "--no-progress")
    assert "not made by pcm-lite" in refusal(code, err, "make-data")
    assert snapshot(thesis) == before
    # a database that make-data did not write (ScenarioNet's, say): refused, then added to with --force
    other = tmp_path / "scenarionet_db"
    write_dataset(other, [tiny_raw_scenario(i) for i in range(4)])
    theirs = snapshot(other)
    code, _, err = run_main(capsys, "make-data", "--city", "gridtown", "--n", "2", "--out", other,
                            "--no-progress")
    refusal(code, err, "make-data")
    assert snapshot(other) == theirs
    code, _, err = run_main(capsys, "make-data", "--city", "gridtown", "--n", "2", "--out", other,
                            "--no-progress", "--force")
    assert code == 0, err
    assert len(listed(other)) == 6
    kept = {k: v for k, v in snapshot(other).items() if k in theirs and not k.startswith("dataset_")}
    assert kept == {k: v for k, v in theirs.items() if not k.startswith("dataset_")}


def test_make_data_city_all_checks_every_sub_folder_first(tmp_path, capsys):
    out = tmp_path / "cities"
    thesis = thesis_folder(out, "riverside")  # one of the cities' folders holds someone's files
    before = snapshot(thesis)
    code, _, err = run_main(capsys, "make-data", "--city", "all", "--n", "1", "--out", out, "--no-progress")
    assert "riverside" in refusal(code, err, "make-data")
    assert snapshot(thesis) == before and sorted(p.name for p in out.iterdir()) == ["riverside"]


# ------------------------------------------------------------------------------------------------------------
# train
# ------------------------------------------------------------------------------------------------------------
def test_train_on_a_finished_run_refuses_without_resume_or_force(tmp_path, capsys):
    run, data = tmp_path / "run", sample_dir() / "gridtown" / "train"
    args = ["train", "--data", data, "--max-steps", "1", "--epochs", "1", "--no-progress", "--out", run]
    code, _, err = run_main(capsys, *args)
    assert code == 0, err
    assert all((run / f).is_file() for f in RUN_FILES)
    (run / "notes.txt").write_bytes(THESIS)
    before = snapshot(run)
    code, _, err = run_main(capsys, *args)
    line = refusal(code, err, "train")
    assert f"--resume {run / 'last.pt'}" in line and "already holds a training run" in line
    assert snapshot(run) == before  # best.pt and the rest: byte for byte


def test_train_force_deletes_the_old_run_files_first_and_nothing_else(tmp_path, capsys, monkeypatch):
    import pcm_lite.cli.train as cli_train

    run = tmp_path / "run"
    run.mkdir()
    for f in RUN_FILES:
        (run / f).write_bytes(b"old " + f.encode())
    (run / "notes.txt").write_bytes(THESIS)

    def fake_train(cfg, folders, out_dir, **kw):  # a run that writes last.pt only (no best.pt)
        (Path(out_dir) / "last.pt").write_bytes(b"new")
        return {"best_metrics": {}, "steps": 1, "total_steps": 1, "wall_s": 0.0, "n_train": 1, "n_val": 0,
                "best": None, "last": str(Path(out_dir) / "last.pt"), "out_dir": str(out_dir)}

    monkeypatch.setattr(cli_train, "train", fake_train)
    args = ["train", "--city", "gridtown", "--no-progress", "--out", run]
    code, _, err = run_main(capsys, *args)
    refusal(code, err, "train")
    assert (run / "best.pt").read_bytes() == b"old best.pt"
    code, _, err = run_main(capsys, *args, "--force")
    assert code == 0, err
    assert sorted(p.name for p in run.iterdir()) == [MARKER, "last.pt", "notes.txt"]  # no stale best.pt
    assert (run / "notes.txt").read_bytes() == THESIS and (run / "last.pt").read_bytes() == b"new"
    # a non-empty folder without a run and not made by train: refused, --force keeps its files
    thesis = thesis_folder(tmp_path)
    before = snapshot(thesis)
    new_run = ["train", "--city", "gridtown", "--no-progress", "--out", thesis]
    code, _, err = run_main(capsys, *new_run)
    assert "not made by pcm-lite" in refusal(code, err, "train") and snapshot(thesis) == before
    code, _, err = run_main(capsys, *new_run, "--force")
    assert code == 0, err
    assert {k: v for k, v in snapshot(thesis).items() if k in before} == before
    # the default run folder (no --out) is guarded the same way
    monkeypatch.setattr(cli_train, "_default_out_dir", lambda cfg, model: run)
    code, _, err = run_main(capsys, "train", "--city", "gridtown", "--no-progress")
    assert f"the run folder {run} already holds a training run" in refusal(code, err, "train")
    # a folder train made that holds no run yet is taken as it is
    fresh = tmp_path / "fresh"
    assert run_main(capsys, "train", "--city", "gridtown", "--no-progress", "--out", fresh)[0] == 0
    (fresh / "last.pt").unlink()
    assert run_main(capsys, "train", "--city", "gridtown", "--no-progress", "--out", fresh)[0] == 0


# ------------------------------------------------------------------------------------------------------------
# preprocess
# ------------------------------------------------------------------------------------------------------------
def test_preprocess_refuses_a_folder_that_is_not_a_cache_and_deletes_only_shards(tmp_path, capsys, tiny_db):
    thesis = thesis_folder(tmp_path)
    before = snapshot(thesis)
    code, _, err = run_main(capsys, "preprocess", tiny_db, "--out", thesis, "--no-progress")
    assert "not made by pcm-lite" in refusal(code, err, "preprocess")
    assert snapshot(thesis) == before
    (thesis / "shards" / "my_data").mkdir(parents=True)  # not a shard: no info.json
    (thesis / "shards" / "my_data" / "table.csv").write_bytes(THESIS)
    (thesis / "index-mine.npy").write_bytes(THESIS)
    before = snapshot(thesis)
    code, _, err = run_main(capsys, "preprocess", tiny_db, "--out", thesis, "--no-progress", "--force")
    assert code == 0, err
    assert {k: v for k, v in snapshot(thesis).items() if k in before} == before
    # a cache made by preprocess is taken again; a shard no longer in the data is removed, nothing else
    cache = tmp_path / "cache_dir"
    assert run_main(capsys, "preprocess", tiny_db, "--out", cache, "--no-progress")[0] == 0
    stale = next((cache / "shards").iterdir())
    old = cache / "shards" / "old-00000000-00000"
    stale.rename(old)
    (cache / "shards" / "notes").mkdir()
    (cache / "shards" / "notes" / "a.txt").write_bytes(THESIS)
    code, out, err = run_main(capsys, "preprocess", tiny_db, "--out", cache, "--no-progress")
    assert code == 0, err
    assert not old.exists() and (cache / "shards" / "notes" / "a.txt").read_bytes() == THESIS


def test_papermill_parameters_are_typed_by_their_defaults():
    """``-p FULL false`` is False (not the true-ish string "false"); a wrong type is one clear error."""
    from pcm_lite.course.hygiene import parse_value, typed_parameter

    assert typed_parameter("FULL", parse_value("false"), False) is False
    assert typed_parameter("FULL", parse_value("False"), False) is False
    assert typed_parameter("FULL", "yes", False) is True
    assert typed_parameter("SEED", parse_value("3"), 0) == 3
    assert typed_parameter("LR", parse_value("1"), 0.5) == 1.0
    assert typed_parameter("NAME", 3, "x") == "3"
    for name, value, default in (("FULL", "fals", False), ("SEED", "1.5", 0), ("SEED", True, 0),
                                 ("LR", "fast", 0.5)):
        with pytest.raises(ValueError, match=name):
            typed_parameter(name, parse_value(value) if isinstance(value, str) else value, default, "nb")

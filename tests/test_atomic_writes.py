"""Files a run writes survive a full disk: atomic writes, a journal that loses nothing, strict
JSON in the journal, and ``hil run --resume`` over a damaged plan.json.

The disk is filled two ways: by patching ``os.write`` / ``os.sendfile`` so that a write into
one file stops half-way with ENOSPC (always), and for real on a tiny tmpfs (only as root
where ``mount`` works; skipped otherwise).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hil.common.atomic import FileWriteError, atomic_open, atomic_write_bytes, atomic_write_text
from hil.cli import DEFAULT_CONFIG, main
from hil.common.journal import Journal, read_journal
from hil.planning.plan_store import load_plan_file, plan_path

ENOSPC_TEXT = os.strerror(errno.ENOSPC)  # "No space left on device"


def _fd_path(fd: int) -> str:
    try:
        return os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        return ""


def _disk_full_for(monkeypatch, match) -> list[str]:
    """From now on a write into a file whose path satisfies ``match`` writes part of its data
    and then fails with ENOSPC, as on a disk that fills up. Returns the list of paths hit."""
    real_write, real_sendfile = os.write, os.sendfile
    hits: list[str] = []

    def write(fd, data):
        path = _fd_path(fd)
        if match(path):
            hits.append(path)
            part = bytes(data[:len(data) // 2])
            if part:
                real_write(fd, part)
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_write(fd, data)

    def sendfile(out_fd, in_fd, offset, count):  # shutil.copyfile's fast path
        path = _fd_path(out_fd)
        if match(path):
            hits.append(path)
            real_sendfile(out_fd, in_fd, offset, min(count, 1000))
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        return real_sendfile(out_fd, in_fd, offset, count)

    monkeypatch.setattr(os, "write", write)
    monkeypatch.setattr(os, "sendfile", sendfile)
    return hits


def _named(name: str, directory: Path):
    """Matches ``directory/name`` and its atomic temporary files (``.name.*``)."""
    def match(path: str) -> bool:
        p = Path(path)
        return p.parent == directory and (p.name == name or p.name.startswith(f".{name}."))
    return match


# ---------------------------------------------------------------------------------------
# the helper


def test_atomic_write_on_a_full_disk_keeps_the_old_file_and_names_the_destination(tmp_path, monkeypatch):
    dest = tmp_path / "report.txt"
    dest.write_text("the old report\n")
    hits = _disk_full_for(monkeypatch, _named("report.txt", tmp_path))
    with pytest.raises(OSError) as info:
        atomic_write_text(dest, "a new report, longer than the old one\n" * 100)
    assert hits, "the write never reached the disk"
    exc = info.value
    assert isinstance(exc, FileWriteError) and exc.errno == errno.ENOSPC
    assert exc.filename == str(dest)  # the destination, not the temporary file
    assert str(exc) == f"{ENOSPC_TEXT} while writing {dest}"
    assert dest.read_text() == "the old report\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.txt"]  # no temporary file left


def test_atomic_writers_publish_only_complete_files_with_the_usual_mode(tmp_path):
    dest = tmp_path / "sub" / "a.bin"
    atomic_write_bytes(dest, b"\x00\x01" * 5000)
    assert dest.read_bytes() == b"\x00\x01" * 5000
    umask = os.umask(0o022)
    os.umask(umask)
    assert dest.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    with pytest.raises(RuntimeError):
        with atomic_open(dest, "wb") as fh:
            fh.write(b"half")
            raise RuntimeError("the writer failed")
    assert dest.read_bytes() == b"\x00\x01" * 5000
    assert sorted(p.name for p in dest.parent.iterdir()) == ["a.bin"]


# ---------------------------------------------------------------------------------------
# the journal


def test_journal_writes_non_finite_numbers_as_null_strict_json(tmp_path):
    path = tmp_path / "journal.jsonl"
    with Journal(path) as j:
        j.write("calibration", exposure=1, ok=False, rms_px=float("nan"), predicted_px=np.float64("inf"),
                pose=np.array([[1.0, np.nan], [-np.inf, 2.0]]), direction=[np.nan] * 3, n=np.int64(3))
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text

    def no_constant(name):
        raise ValueError(f"non-standard JSON constant {name}")

    rec = json.loads(text.splitlines()[0], parse_constant=no_constant)
    assert rec["rms_px"] is None and rec["predicted_px"] is None
    assert rec["pose"] == [[1.0, None], [None, 2.0]] and rec["direction"] == [None, None, None] and rec["n"] == 3
    assert read_journal(path) == [rec]
    assert np.isnan(np.asarray(rec["direction"], dtype=float)).all()  # how a reader gets NaN back


def test_report_readers_take_null_numbers_from_the_journal(tmp_path):
    from drivers.config import scenario_from_dict
    from drivers.detector import ConeBeamGeometry
    from hil.reporting.results import calibration_text, write_geometry

    sc = scenario_from_dict({})
    geometry = ConeBeamGeometry.from_lab(sc.lab, 4)
    pose = np.eye(4)
    exposure = {"type": "exposure", "waypoint": 0, "homing": False, "use": True, "reported_pose": pose.tolist()}
    failed = {"type": "calibration", "exposure": 1, "ok": False, "reason": "too few spheres matched (3 < 12)",
              "pose": pose.tolist(), "rms_px": None, "predicted_px": None, "detected": 5, "rejected": 2,
              "matched": 3, "times_ms": {}}
    ok = dict(failed, exposure=0, ok=True, reason="", rms_px=0.2, predicted_px=0.05, matched=40)
    records = [dict(exposure, exposure=0, image="projections/exp_00000.tif"),
               dict(exposure, waypoint=1, exposure=1, image="projections/exp_00001.tif"), ok, failed]
    write_geometry(tmp_path, sc, records, geometry)
    rows = (tmp_path / "geometry" / "views.csv").read_text().splitlines()
    assert len(rows) == 3 and ",nan,nan," in rows[2]
    text = calibration_text(sc, records, geometry)
    assert "failed: 1 x" in text and "median 0.200 px" in text
    # no view calibrated at all: the geometry files are still written (no RTK file: it cannot be empty)
    write_geometry(tmp_path / "none", sc, records[1:2] + [failed], geometry)
    assert (tmp_path / "none" / "geometry" / "usable.txt").read_text() == ""


def test_journal_tolerates_a_torn_last_line_with_a_note(tmp_path, caplog):
    path = tmp_path / "journal.jsonl"
    with Journal(path) as j:
        j.write("start", n=1)
        j.write("exposure", waypoint=3)
    with open(path, "ab") as f:
        f.write(b'{"type": "exposure", "waypoi')  # a write cut off by a kill or a full disk
    with caplog.at_level(logging.WARNING, logger="hil.common.journal"):
        recs = read_journal(path)
    assert [r["type"] for r in recs] == ["start", "exposure"]
    notes = [r.getMessage() for r in caplog.records if r.name == "hil.common.journal"]
    assert len(notes) == 1 and str(path) in notes[0] and "last line is incomplete" in notes[0], notes
    with Journal(path) as j:  # appending goes on after it: the torn line is ended first
        j.write("done")
    assert [r["type"] for r in read_journal(path)] == ["start", "exposure", "done"]


def test_journal_on_a_full_disk_names_the_file_and_keeps_every_record(tmp_path, monkeypatch):
    path = tmp_path / "journal.jsonl"
    j = Journal(path)
    j.write("start", n=1)
    j.write("exposure", waypoint=3, q=[0.1] * 7)
    before = path.read_bytes()
    hits = _disk_full_for(monkeypatch, _named("journal.jsonl", tmp_path))
    with pytest.raises(OSError) as info:
        j.write("exposure", waypoint=4, q=[0.2] * 7)
    assert hits
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert str(path) in str(info.value)
    assert path.read_bytes() == before  # the half-written record is taken back
    monkeypatch.undo()
    j.write("done")  # once there is space again, the journal goes on where it was
    j.close()
    assert [r["type"] for r in read_journal(path)] == ["start", "exposure", "done"]


# ---------------------------------------------------------------------------------------
# whole runs (the CLI, in this process: a 6-way-point circle, no images)

SHORT = ("trajectory.kind='circular'", "trajectory.circular_count=6", "planning.workers=1",
         "detector.backend='none'", "faults=[]", "run.exposure_s=0.0")


def _sets(*overrides: str) -> list[str]:
    return [x for o in overrides for x in ("--set", o)]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A complete short run: (run directory, plan cache directory)."""
    base = tmp_path_factory.mktemp("short_run")
    rc = main(["run", "--config", str(DEFAULT_CONFIG)]
              + _sets(*SHORT, f"planning.cache_dir='{base / 'cache'}'", f"run.output_dir='{base / 'runs'}'"))
    assert rc == 0
    (run_dir,) = (base / "runs").iterdir()
    return run_dir, base / "cache"


def _copy(short_run, tmp_path) -> tuple[Path, Path]:
    run_dir, cache = short_run
    shutil.copytree(run_dir, tmp_path / "run")
    shutil.copytree(cache, tmp_path / "cache")
    return tmp_path / "run", tmp_path / "cache"


def _resume(run_dir: Path, cache: Path) -> int:
    return main(["run", "--resume", str(run_dir)] + _sets(f"planning.cache_dir='{cache}'"))


@pytest.mark.parametrize("cache_state", ["cached", "no cache"])
def test_resume_restores_a_truncated_plan_json(short_run, tmp_path, capsys, cache_state):
    run_dir, cache = _copy(short_run, tmp_path)
    good = (run_dir / "plan.json").read_bytes()
    (run_dir / "plan.json").write_bytes(good[:len(good) // 3])  # cut off by a full disk
    if cache_state == "no cache":
        shutil.rmtree(cache)
    capsys.readouterr()
    assert _resume(run_dir, cache) == 0
    out = capsys.readouterr().out
    assert f"--resume: {run_dir / 'plan.json'} is damaged and not used (not complete JSON" in out, out
    assert ("restored it from the plan cache" if cache_state == "cached" else "replanned and rewrote it") in out
    restored = load_plan_file(run_dir / "plan.json")  # complete and verified again
    assert plan_path(cache, restored.env_id, restored.request_id).read_bytes() == (run_dir / "plan.json").read_bytes()
    if cache_state == "cached":
        assert (run_dir / "plan.json").read_bytes() == good
    else:  # the same plan again, planned anew (only its creation time differs)
        original = load_plan_file(short_run[0] / "plan.json")
        assert restored.q.tobytes() == original.q.tobytes() and restored.pieces == original.pieces
    starts = [r for r in read_journal(run_dir / "journal.jsonl") if r["type"] == "start"]
    assert len(starts) == 2 and all(r["request_id"] == restored.request_id for r in starts)


def test_full_disk_writing_plan_json_names_it_and_keeps_the_old_copy(short_run, tmp_path, capsys, monkeypatch):
    run_dir, cache = _copy(short_run, tmp_path)
    before = (run_dir / "plan.json").read_bytes()
    journal = (run_dir / "journal.jsonl").read_bytes()
    hits = _disk_full_for(monkeypatch, _named("plan.json", run_dir))
    capsys.readouterr()
    assert _resume(run_dir, cache) == 1
    assert hits
    err = capsys.readouterr().err
    assert f"error: {ENOSPC_TEXT} while writing {run_dir / 'plan.json'}" in err, err
    assert (run_dir / "plan.json").read_bytes() == before
    assert (run_dir / "journal.jsonl").read_bytes() == journal
    assert not list(run_dir.glob(".plan.json.*"))
    monkeypatch.undo()  # space again: the run resumes
    assert _resume(run_dir, cache) == 0


def test_full_disk_writing_the_journal_names_it_and_keeps_every_line(short_run, tmp_path, capsys, monkeypatch):
    run_dir, cache = _copy(short_run, tmp_path)
    journal = (run_dir / "journal.jsonl").read_bytes()
    hits = _disk_full_for(monkeypatch, _named("journal.jsonl", run_dir))
    capsys.readouterr()
    assert _resume(run_dir, cache) == 1
    assert hits
    err = capsys.readouterr().err
    assert f"error: {ENOSPC_TEXT} while writing {run_dir / 'journal.jsonl'}" in err, err
    assert (run_dir / "journal.jsonl").read_bytes() == journal


# ---------------------------------------------------------------------------------------
# a real full disk: a tiny tmpfs (root only)

PAGE = os.sysconf("SC_PAGE_SIZE")


@pytest.fixture
def tiny_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a tmpfs needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(disk: Path, leave_pages: int) -> Path:
    """Fill ``disk`` up to ``leave_pages`` free pages with a filler file; returns it."""
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\xff" * (64 * PAGE))
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
        try:
            while True:
                f.write(b"\xff" * PAGE)
        except OSError:
            pass
        f.truncate(max(0, (os.fstat(f.fileno()).st_size // PAGE - leave_pages) * PAGE))
    st = os.statvfs(disk)
    assert st.f_bavail * st.f_frsize == leave_pages * PAGE
    return filler


def test_real_full_disk_new_run_then_resume(tiny_disk, tmp_path, capsys):
    """The disk fills while a new run writes plan.json: the run stops naming the file and no
    truncated plan.json is left; with space again, --resume completes the run."""
    from drivers.config import load_scenario
    from hil.execution.acquisition import write_scenario

    sets = SHORT + ("trajectory.circular_count=24", f"planning.cache_dir='{tmp_path / 'cache'}'",
                    f"run.output_dir='{tiny_disk / 'runs'}'")
    probe = tmp_path / "probe.toml"
    write_scenario(load_scenario(DEFAULT_CONFIG, sets), probe)
    assert main(["plan", "--config", str(DEFAULT_CONFIG)] + _sets(*sets)) == 0  # the plan, in the cache
    (cached,) = (tmp_path / "cache").glob("plan-*.json")
    plan_pages = -(-cached.stat().st_size // PAGE)
    assert plan_pages >= 2
    # room for scenario.toml and for a part of plan.json only
    filler = _fill(tiny_disk, -(-probe.stat().st_size // PAGE) + plan_pages - 1)
    capsys.readouterr()
    assert main(["run", "--config", str(DEFAULT_CONFIG)] + _sets(*sets)) == 1
    (run_dir,) = (tiny_disk / "runs").iterdir()
    err = capsys.readouterr().err
    assert f"error: {ENOSPC_TEXT} while writing {run_dir / 'plan.json'}" in err, err
    assert sorted(p.name for p in run_dir.iterdir()) == ["scenario.toml"]  # no half plan.json
    filler.unlink()
    assert main(["run", "--resume", str(run_dir)]) == 0
    assert (run_dir / "plan.json").read_bytes() == cached.read_bytes()
    assert read_journal(run_dir / "journal.jsonl")[-1]["type"] == "done"


def test_real_full_disk_journal_append(tiny_disk):
    path = tiny_disk / "journal.jsonl"
    j = Journal(path)
    j.write("start", n=1)
    before = path.read_bytes()
    filler = _fill(tiny_disk, 0)
    with pytest.raises(OSError) as info:
        j.write("exposure", note="x" * (3 * PAGE))  # needs pages the disk no longer has
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(path)
    assert path.read_bytes() == before
    filler.unlink()
    j.write("done")
    j.close()
    assert [r["type"] for r in read_journal(path)] == ["start", "done"]

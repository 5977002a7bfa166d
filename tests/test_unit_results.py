"""Issue 24, part B: one unit per result, inputs checked, bounds (reproductions 4, 5, 7, 8, 10).

Each test runs the command line in a child process as a user would (the style of
tests/test_fault_injection.py): kills and full disks are injected with strace
(``-e inject=SYSCALL:signal=SIGKILL`` / ``:error=ENOSPC``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from test_fault_injection import _strays, small  # noqa: F401 (the fixture: a.npz and target.obj)

CLI = [sys.executable, "-m", "pipeline.cli"]
STRACE = shutil.which("strace") or "/usr/bin/strace"


def _run(args, cwd, strace=(), timeout=120):
    return subprocess.run([*strace, *CLI, *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _one_error_line(proc, *names, code=2) -> str:
    """The run failed with exit ``code`` (2 bad input, 3 environment) and one line on stderr naming each of ``names``."""
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nearrigid: error: "), proc.stderr
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]




@pytest.fixture()
def segmented(small):
    assert _run(["segment", "a.npz", "-o", "out", "-q"], small).returncode == 0
    return small


# ------------------------------------------------------------------ 8, 10: bounds and regular files


@pytest.mark.parametrize("fps", ["1e308", "1e-300", "0", "-5", "1000.5"])
def test_8_fps_out_of_range_is_refused_everywhere_before_any_work(segmented, fps):
    d = segmented
    runs = {
        "export": ["export", "out", "-o", "x.glb", "--fps", fps],
        "segment --export": ["segment", "a.npz", "-o", "s", "--export", "glb", "--fps", fps],
        "batch --export": ["batch", "a.npz", "-o", "b", "--export", "glb", "--fps", fps, "-j", "0"],
        "transfer --cache": ["transfer", "a.npz", "--target", "target.obj", "-o", "t", "--plain",
                             "--cache", "t.usdc", "--fps", fps],
        "view": ["view", "out", "--fps", fps, "--screenshot", "v.png"],
    }
    for what, args in runs.items():
        before = set(os.listdir(d))
        _one_error_line(_run([*args, "-q"], d), "--fps", "1000")
        assert set(os.listdir(d)) == before, what  # nothing written, not even a folder


def test_8_fps_at_the_bounds_is_written_as_asked(segmented):
    from pipeline.io.gltf import read_glb

    for fps in (1000.0, 0.001):
        assert _run(["export", "out", "-o", "x.glb", "--fps", fps, "-q"], segmented).returncode == 0
        times = read_glb(segmented / "x.glb").times
        assert np.all(np.isfinite(times))
        np.testing.assert_allclose(np.diff(times), 1.0 / fps, rtol=1e-6)


def test_10_parts_above_the_stated_maximum_is_refused_before_the_search(small):
    from nearrigid.constants import MAX_PARTS, MIN_FACES_PER_PART

    faces = len(np.load(small / "a.npz")["faces"])
    top = min(MAX_PARTS, faces // MIN_FACES_PER_PART)
    line = _one_error_line(_run(["segment", "a.npz", "-o", "o", "-q", "--parts", top + 1], small), "--parts")
    assert f"at most {top}" in line
    _one_error_line(_run(["segment", "a.npz", "-o", "o", "-q", "--parts", 1000], small), "--parts", MAX_PARTS)
    _one_error_line(_run(["batch", "a.npz", "-o", "b", "-q", "-j", "0", "--parts", 1000], small), "parts", MAX_PARTS)
    assert not (small / "o").exists()


@pytest.mark.parametrize("kind", ["fifo", "device", "folder"])
def test_10_inputs_must_be_regular_files_no_hang(small, kind):
    d = small
    if kind == "fifo":
        os.mkfifo(d / "in.npz")
        os.mkfifo(d / "in.obj")
        os.mkfifo(d / "names.json")
        npz, obj, js = d / "in.npz", d / "in.obj", d / "names.json"
    elif kind == "device":
        npz = obj = js = Path("/dev/zero")
    else:
        for n in ("in.npz", "in.obj", "names.json"):
            (d / n).mkdir()
        npz, obj, js = d / "in.npz", d / "in.obj", d / "names.json"
    assert _run(["segment", "a.npz", "-o", "out", "-q"], d).returncode == 0
    runs = [["segment", npz, "-o", "o1"], ["info", obj],
            ["transfer", "a.npz", "--target", obj, "-o", "o2", "--plain"],
            ["transfer", "a.npz", "--target", "target.obj", "-o", "o3", "--markers", obj],
            ["export", "out", "-o", "x.glb", "--joint-names", js],
            ["view", "a.npz", "--labels", npz, "--screenshot", "v.png"],
            ["render", "out", "-o", "r.png", "--input", npz]]
    if kind != "folder":  # a folder is a folder input for segment / info: its own message
        runs.append(["segment", "a.npz", "-o", "o4", "--reference", obj])
    for args in runs:
        proc = _run([*args, "-q"], d, timeout=60)  # a FIFO opened would block: the timeout fails the test
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr, (args, proc.stderr)


# ------------------------------------------------------------------ 5: the sheet is part of the unit


def _listing(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_5_segment_render_draws_the_sheet_before_the_swap(segmented, monkeypatch, capsys):
    """A full disk while drawing sheet.png: exit 2 naming the file, the old result byte for byte,
    nothing new swapped in, no temporary left; without the fault the sheet lands with the result."""
    import errno

    from pipeline.cli import main
    from pipeline.qa import render

    d = segmented
    monkeypatch.chdir(d)
    old = _listing(d / "out")

    def full_disk(path, image):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(render, "write_png", full_disk)
    code = main(["segment", "a.npz", "-o", "out", "--force", "--render", "-q", "--delta", "0.3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3 and len(err) == 1 and "sheet.png" in err[0] and "No space left" in err[0], err
    assert _listing(d / "out") == old
    assert sorted(os.listdir(d)) == sorted(["a.npz", "target.obj", "out"]), os.listdir(d)
    monkeypatch.undo()
    monkeypatch.chdir(d)
    assert main(["segment", "a.npz", "-o", "out", "--force", "--render", "-q", "--delta", "0.3"]) == 0
    report = json.loads((d / "out" / "report.json").read_text())
    assert "sheet.png" in report["outputs"]["files"] and (d / "out" / "sheet.png").is_file()
    assert report["parameters"]["segment"]["delta"] == 0.3


# ------------------------------------------------------------------ 4: an export and its report are one unit


def _pair_state(glb: Path) -> str:
    """"old" / "new" (fps 10 / 20) of a file whose report describes it, or "landing"; anything
    else (a report describing another file, a cut-off file) fails."""
    from pipeline.io.gltf import read_glb
    from pipeline.io.provenance import file_sha256

    fps = round(1.0 / float(np.diff(read_glb(glb).times).mean()), 6)
    rep = json.loads(Path(str(glb) + ".export.json").read_text())
    if rep["state"] == "landing":
        assert file_sha256(glb) in (rep["replacing_sha256"], rep["landing_sha256"]), rep
        return "landing"
    assert rep["state"] == "complete" and rep["file_sha256"] == file_sha256(glb), "a report describing another file"
    assert rep["fps"] == fps
    return {10.0: "old", 20.0: "new"}[fps]


def _main_writes(args, cwd, scratch: Path, call: str = "write") -> int:
    log = scratch / "writes.txt"
    proc = _run(args, cwd, [STRACE, "-f", "-qq", "-o", str(log), "-e", f"trace={call}"])
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in log.read_text().splitlines() if f" {call}(" in ln]
    main_pid = lines[0].split()[0]
    return sum(1 for ln in lines if ln.split()[0] == main_pid)


def test_4_export_on_a_full_disk_at_every_write_keeps_the_pair(segmented):
    """ENOSPC injected at each write of the export in turn: exit 2 in one line naming a path, and the
    folder holds the old pair, or the old file with a landing record, never a report of another
    file; no temporary is left behind; the next export replaces the pair."""
    d = segmented
    glb = d / "a.glb"
    base = ["export", "out", "-o", glb, "-q"]
    assert _run([*base, "--fps", "10"], d).returncode == 0
    pristine = {n: (d / n).read_bytes() for n in ("a.glb", "a.glb.export.json")}
    n = _main_writes([*base, "--fps", "20"], d, d / "out")
    assert n >= 3
    for k in range(1, n + 1):
        for name, data in pristine.items():
            (d / name).write_bytes(data)
        proc = _run([*base, "--fps", "20"], d, [STRACE, "-f", "-qq", "-o", "/dev/null", "-e", "trace=write",
                                                "-e", f"inject=write:error=ENOSPC:when={k}"])
        if proc.returncode == 0:  # a write whose failure nothing needs (none so far): the new pair
            assert _pair_state(glb) == "new", k
        else:
            line = _one_error_line(proc, "No space left", code=3)
            assert str(d) in line or "a.glb" in line, line
            assert "a.glb" + os.sep not in line and ".tmp-" not in line, line  # the user's file, not the staged copy
            assert _pair_state(glb) in ("old", "landing"), k
        assert _strays(d, "a.glb") == [] and _strays(d, "a.glb.export.json") == [], (k, os.listdir(d))
    assert _run([*base, "--fps", "20"], d).returncode == 0 and _pair_state(glb) == "new"


def test_4_export_never_overwrites_a_file_nearrigid_did_not_write(segmented):
    d = segmented
    theirs = {"my.glb": b"glTF from another tool", "my.usda": b"#usda 1.0\n", "my.fbx": b"Kaydara FBX Binary",
              "notes.glb.export.json": b'{"mine": true}', "horse.export.json": b'{"a name nobody gave": 1}'}
    for name, data in theirs.items():
        (d / name).write_bytes(data)
    for dest in ("my.glb", "my.usda", "my.fbx"):
        _one_error_line(_run(["export", "out", "-o", dest, "-q"], d), dest, "did not write")
    _one_error_line(_run(["export", "out", "-o", "notes.glb", "-q"], d), "notes.glb.export.json")
    (d / "c.abc").write_bytes(b"not ours")
    _one_error_line(_run(["transfer", "a.npz", "--target", "target.obj", "-o", "t", "--plain", "--cache", "c.abc",
                          "-q"], d), "c.abc", "did not write")
    assert not (d / "t").exists()
    for name, data in theirs.items():
        assert (d / name).read_bytes() == data, name
    # Ours: replaced, the glTF and the USD with separate reports in one folder, each naming its file's hash.
    from pipeline.io.provenance import file_sha256

    for _ in range(2):
        for dest in ("horse.glb", "horse.usda"):
            assert _run(["export", "out", "-o", dest, "-q"], d).returncode == 0
            rep = json.loads((d / f"{dest}.export.json").read_text())
            assert rep["file_sha256"] == file_sha256(d / dest) and rep["file"] == dest
        for cache in ("c.usdc", "c2.abc"):
            args = ["transfer", "a.npz", "--target", "target.obj", "-o", "t", "--plain", "--cache", cache, "-q", "--force"]
            assert _run(args, d).returncode == 0, cache
    assert (d / "horse.export.json").read_bytes() == theirs["horse.export.json"]  # the reproduction: never touched


# ------------------------------------------------------------------ 7: the input recorded and checked


def _edited(src: Path, dest: Path, frame: int = 2, faces: bool = False) -> Path:
    d = dict(np.load(src))
    if faces:
        d["faces"] = d["faces"][:, [1, 2, 0]].copy()  # the same triangles, another corner order
    else:
        d["frames"][frame] += 0.01
    np.savez(dest, **d)
    return dest


def test_7_report_records_the_input_by_absolute_path_and_hashes(segmented):
    from pipeline.io.readers import read_animation
    from pipeline.io.recorded_input import part_digests

    rep = json.loads((segmented / "out" / "report.json").read_text())
    anim = read_animation(segmented / "a.npz")
    assert rep["input"]["paths"] == [str(segmented / "a.npz")]
    assert rep["input"]["content_sha256"] == anim.digest()
    assert {k: rep["input"][k] for k in ("faces_sha256", "reference_sha256")} == part_digests(anim.frames, anim.faces)
    assert {k: rep["clips"][0][k] for k in ("faces_sha256", "reference_sha256")} == part_digests(anim.frames, anim.faces)


@pytest.mark.parametrize("how, differs", [("frame", "other frames after the reference pose"),
                                          ("reference", "another reference pose"), ("faces", "other faces")])
def test_7_an_edited_input_is_refused_by_render_view_and_export_naming_what_differs(segmented, how, differs):
    d = segmented
    original = (d / "a.npz").read_bytes()
    _edited(d / "a.npz", d / "a.npz", frame=0 if how == "reference" else 2, faces=how == "faces")
    for args in (["render", "out", "-o", "s.png"], ["view", "out", "--screenshot", "v.png"],
                 ["export", "out", "-o", "x.glb"]):
        line = _one_error_line(_run([*args, "-q"], d), d / "a.npz", differs)
        assert "out" in line, line
    assert not any((d / n).exists() for n in ("s.png", "v.png", "x.glb", "x.glb.export.json"))  # no window: no screenshot
    (d / "a.npz").write_bytes(original)
    assert _run(["render", "out", "-o", "s.png", "-q"], d).returncode == 0


def test_7_render_from_another_folder_reads_the_recorded_file_not_a_namesake(segmented):
    d = segmented
    (d / "elsewhere").mkdir()
    _edited(d / "a.npz", d / "elsewhere" / "a.npz")  # a namesake, the same shape
    assert _run(["render", "../out", "-o", "s.png", "-q", "--tile", "48", "32"], d / "elsewhere").returncode == 0
    (d / "a.npz").rename(d / "moved.npz")  # moved: named by its absolute path, one line
    _one_error_line(_run(["render", "../out", "-o", "s2.png", "-q"], d / "elsewhere"), d / "a.npz", "--input")
    _one_error_line(_run(["render", "out", "-o", "s2.png", "-q", "--input", "elsewhere/a.npz"], d), "elsewhere/a.npz",
                    "other frames")
    assert _run(["render", "out", "-o", "s2.png", "-q", "--input", "moved.npz", "--tile", "48", "32"], d).returncode == 0


def test_7_a_result_of_one_animation_read_without_clips_records_absolute_paths(small, monkeypatch):
    """The API path (read_animation, no clips): report.json's input.paths is absolute, and render
    run elsewhere reads that file and checks its hash."""
    from pipeline.io.outputs import write_results
    from pipeline.io.readers import read_animation
    from pipeline.params import PipelineParams
    from pipeline.run import segment_animation

    monkeypatch.chdir(small)
    anim = read_animation("a.npz")
    assert not anim.clips
    params = PipelineParams()
    write_results("api", anim, segment_animation(anim, params), params)
    rep = json.loads((small / "api" / "report.json").read_text())
    assert "clips" not in rep and rep["input"]["paths"] == [str(small / "a.npz")]
    (small / "sub").mkdir()
    _edited(small / "a.npz", small / "sub" / "a.npz")
    assert _run(["render", "../api", "-o", "s.png", "-q", "--tile", "48", "32"], small / "sub").returncode == 0
    _one_error_line(_run(["render", "api", "-o", "s.png", "-q", "--input", "sub/a.npz"], small), "sub/a.npz",
                    "other frames")


def test_7_render_of_a_transfer_checks_its_source(small):
    d = small
    args = ["transfer", "a.npz", "--target", "target.obj", "-o", "t", "--plain", "-q"]
    assert _run(args, d).returncode == 0
    rep = json.loads((d / "t" / "report.json").read_text())
    assert rep["source_input"]["paths"] == [str(d / "a.npz")]
    _edited(d / "a.npz", d / "a.npz")
    _one_error_line(_run(["render", "t", "-o", "s.png", "-q"], d), d / "a.npz", "other frames")


def test_4_find_report_trusts_only_a_report_of_the_file_present(tmp_path):
    """The new report is read only when it names the file's sha256; an earlier version's
    ``NAME.export.json`` (no hash) still reads when it names the file and its size."""
    from pipeline.export_job import find_report
    from pipeline.io.provenance import file_sha256

    glb = tmp_path / "h.glb"
    glb.write_bytes(b"glTF" + bytes(40))
    (tmp_path / "h.glb.export.json").write_text(json.dumps(
        {"tool": "nearrigid export", "state": "complete", "file": str(glb), "file_sha256": file_sha256(glb)}))
    assert find_report(glb)["file_sha256"] == file_sha256(glb)
    glb.write_bytes(b"glTF" + bytes(41))  # another file now: its report is not this one
    assert find_report(glb) is None
    (tmp_path / "h.glb.export.json").unlink()
    (tmp_path / "h.export.json").write_text(json.dumps({"tool": "nearrigid export", "file": str(glb), "file_bytes": 45}))
    assert find_report(glb)["file_bytes"] == 45
    (tmp_path / "h.export.json").write_text(json.dumps({"tool": "nearrigid export", "file": str(glb), "file_bytes": 9}))
    assert find_report(glb) is None

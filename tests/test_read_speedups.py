"""Start-up speedups: frame files parsed by forked processes, lazy imports in nearrigid and the CLI.

The forked read must give exactly the serial read's arrays and exactly its error for a bad file;
a worker that dies must neither hang the read nor change its result. ``import nearrigid`` must
not load ``nearrigid.testing.synthetic`` (scipy.ndimage) and ``nearrigid segment`` must not load
``pipeline.batch``, while every name stays reachable.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from helpers import SHARED_DATA
import nearrigid
import pipeline.io.mesh_formats as mesh_formats
import pipeline.io.parallel_read as parallel_read
from pipeline.errors import InputError
from pipeline.io.readers import read_animation
from pipeline.io.writers import write_ply

ROOT = Path(__file__).resolve().parents[1]
GALLOP = SHARED_DATA / "horse-gallop"

# A unit cube: 8 vertices, 12 triangles (closed), its corners moved a little in every frame.
BOX_V = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
BOX_F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def obj_text(V, F, face_form="{}") -> str:
    # repr: the shortest text that reads back to the same double, so exactness is testable.
    return ("".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(V).tolist())
            + "".join("f " + " ".join(face_form.format(i + 1) for i in f) + "\n" for f in np.asarray(F).tolist()))


def off_text(V, F) -> str:
    return (f"OFF\n{len(V)} {len(F)} 0\n" + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in V.tolist())
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in F.tolist()))


def box_frames(n_frames: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return BOX_V[None] + rng.normal(scale=0.05, size=(n_frames, len(BOX_V), 3))


def box_folder(folder: Path, n_frames: int = 9) -> tuple[Path, np.ndarray]:
    """``rest.obj`` and ``f01..`` frames in several spellings and formats, and the frames written."""
    folder.mkdir(parents=True)
    X = box_frames(n_frames)
    (folder / "rest.obj").write_text(obj_text(X[0], BOX_F))
    for t in range(1, n_frames):
        path = folder / f"f{t:02d}.obj"
        if t % 4 == 1:  # the reference's face text: only the vertex lines are parsed
            path.write_text(obj_text(X[t], BOX_F))
        elif t % 4 == 2:  # v//vn corners and CRLF line ends: a full parse
            path.write_bytes(obj_text(X[t], BOX_F, "{0}//{0}").replace("\n", "\r\n").encode())
        elif t % 4 == 3:
            path = path.with_suffix(".off")
            path.write_text(off_text(X[t], BOX_F))
        else:
            write_ply(path.with_suffix(".ply"), X[t], BOX_F, double=True)
    return folder, X


def assert_same_animation(a, b):
    assert a.frame_names == b.frame_names
    assert a.frames.dtype == b.frames.dtype == np.float64 and a.frames.flags.c_contiguous
    assert a.frames.tobytes() == b.frames.tobytes()  # bit for bit, -0.0 and NaN payloads included
    np.testing.assert_array_equal(a.faces, b.faces)


def processes_used(caplog) -> int:
    """The number of reader processes the last read's log line reports (1: none)."""
    lines = [r.getMessage() for r in caplog.records if r.name == "pipeline.io.readers" and "read " in r.getMessage()]
    assert lines, "read_animation logged no summary line"
    last = lines[-1]
    return int(last.rsplit("(", 1)[1].split()[0]) if last.endswith("processes)") else 1


@contextmanager
def deadline(seconds: int):
    """Fail instead of hanging if the block takes longer than ``seconds``."""
    def expired(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# --------------------------------------------------------------------------------------------
# forked reading: same arrays
# --------------------------------------------------------------------------------------------

def test_forked_read_equals_serial_read_on_horse_gallop(caplog):
    caplog.set_level(logging.INFO, logger="pipeline.io.readers")
    serial = read_animation(GALLOP, workers=1)
    assert processes_used(caplog) == 1
    calls = []
    forked = read_animation(GALLOP, workers=2, progress=lambda i, n: calls.append((i, n)))
    assert processes_used(caplog) == 2
    assert serial.n_frames == 49 and serial.frame_names[0] == "horse-gallop"
    assert_same_animation(forked, serial)
    assert calls == [(i, 49) for i in range(1, 50)]
    auto = read_animation(GALLOP)  # whatever the default decides, the same arrays
    assert_same_animation(auto, serial)


def test_forked_read_equals_serial_read_on_mixed_formats(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="pipeline.io.readers")
    folder, X = box_folder(tmp_path / "box")
    serial_calls, forked_calls = [], []
    serial = read_animation(folder, workers=1, progress=lambda i, n: serial_calls.append((i, n)))
    forked = read_animation(folder, workers=3, progress=lambda i, n: forked_calls.append((i, n)))
    assert processes_used(caplog) == 3
    assert_same_animation(forked, serial)
    assert forked_calls == serial_calls == [(i, 9) for i in range(1, 10)]
    # And both are the numbers written (the PLY frames were written as doubles).
    names = ["rest"] + [f"f{t:02d}" for t in range(1, 9)]
    assert serial.frame_names == names
    np.testing.assert_allclose(serial.frames, X, rtol=0, atol=0)


def test_default_reads_small_inputs_here_and_large_ones_forked(tmp_path, monkeypatch):
    import threading

    folder, _ = box_folder(tmp_path / "box")
    frames = sorted(p for p in folder.iterdir() if p.stem != "rest")
    monkeypatch.setattr(threading, "active_count", lambda: 1)  # whatever other tests left running
    monkeypatch.setattr(parallel_read, "_usable_cpus", lambda: 2)
    assert parallel_read._reader_processes(None, frames) == 1  # 8 tiny files: forking costs more
    assert parallel_read._reader_processes(1, frames) == 1
    assert parallel_read._reader_processes(3, frames) == 3  # as asked
    assert parallel_read._reader_processes(50, frames) == len(frames)
    assert parallel_read._reader_processes(4, frames[:1]) == 1
    monkeypatch.setattr(parallel_read, "_FORK_MIN_BYTES", 1)
    assert parallel_read._reader_processes(None, frames) == 2
    assert parallel_read._reader_processes(None, frames[:3]) == 1  # too few files
    monkeypatch.setattr(threading, "active_count", lambda: 2)
    assert parallel_read._reader_processes(None, frames) == 1  # never fork beside another thread
    monkeypatch.setattr(threading, "active_count", lambda: 1)
    monkeypatch.setattr(parallel_read, "_usable_cpus", lambda: 1)
    assert parallel_read._reader_processes(None, frames) == 1


# --------------------------------------------------------------------------------------------
# forked reading: same errors, no hangs
# --------------------------------------------------------------------------------------------

def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-3])  # "f 2 7 6\n" -> "f 2 7": cut off in the last face


def _nan(path: Path) -> None:
    text = path.read_text().splitlines(keepends=True)
    words = text[3].split()
    text[3] = f"{words[0]} {words[1]} nan {words[3]}\n"
    path.write_text("".join(text))


def _extra_vertex(path: Path) -> None:
    path.write_text("v 0.5 0.5 0.5\n" + path.read_text())


@pytest.mark.parametrize("damage, expect", [
    (_truncate, r"f05\.obj: line 20: face with 2 vertices, expected 3 \(file cut off or corrupted\?\)"),
    (_nan, r"f05\.obj: line 4: vertex 3 has a NaN"),
    (_extra_vertex, r"f05\.obj: 9 vertices, but the reference rest\.obj has 8"),
])
def test_bad_file_in_the_middle_gives_the_serial_error(tmp_path, damage, expect):
    folder, _ = box_folder(tmp_path / "box")
    damage(folder / "f05.obj")  # f05 has the reference's face text: the fast path in a worker
    damage(folder / "f06.obj")  # a later bad file is not the one reported
    messages = []
    for workers in (1, 2, 4):
        with deadline(60), pytest.raises(InputError, match=expect) as info:
            read_animation(folder, workers=workers)
        messages.append(str(info.value))
    assert messages[0] == messages[1] == messages[2]
    assert "\n" not in messages[0] and str(folder / "f05.obj") in messages[0]


def slowed(monkeypatch, who: str, seconds: float = 0.05):
    """Make ``who`` ("parent" or "children") sleep before each frame file, so the other process
    reads most of them; returns the list of files this process read."""
    parent = os.getpid()
    plain = mesh_formats._frame_positions
    read_here = []

    def frame_positions(ref, path):
        here = os.getpid() == parent
        if here:
            read_here.append(path.name)
        if here == (who == "parent"):
            time.sleep(seconds)
        return plain(ref, path)

    monkeypatch.setattr(mesh_formats, "_frame_positions", frame_positions)  # forked readers inherit it
    return read_here


@pytest.mark.parametrize("slow", ["parent", "children"])
@pytest.mark.parametrize("bad", [("f02.obj", "f07.off"), ("f07.off",)])
def test_first_bad_file_in_order_is_reported_whichever_process_reads_it(tmp_path, monkeypatch, bad, slow):
    folder, _ = box_folder(tmp_path / "box")
    for name in bad:
        path = folder / name
        path.write_bytes(path.read_bytes().replace(b"\n3 ", b"\n3 -9 ", 1) if path.suffix == ".off"
                         else b"v 0.5 0.5 0.5\n" + path.read_bytes())
    with pytest.raises(InputError) as info:
        read_animation(folder, workers=1)
    serial = str(info.value)
    assert str(folder / bad[0]) in serial
    slowed(monkeypatch, slow)
    for workers in (2, 3):
        with deadline(60), pytest.raises(InputError) as info:
            read_animation(folder, workers=workers)
        assert str(info.value) == serial


def test_bad_file_on_the_full_parse_path_gives_the_serial_error(tmp_path):
    folder, _ = box_folder(tmp_path / "box")
    path = folder / "f06.obj"  # v//vn corners: parsed in full
    path.write_bytes(path.read_bytes().replace(b"f 1//1 2//2 4//4", b"f 1//1 2//2 44//44"))
    messages = []
    for workers in (1, 3):
        with deadline(60), pytest.raises(InputError, match=r"f06\.obj: line \d+: a face references vertex 44") as info:
            read_animation(folder, workers=workers)
        messages.append(str(info.value))
    assert messages[0] == messages[1]


def test_a_worker_that_dies_neither_hangs_nor_changes_the_result(tmp_path, monkeypatch, caplog):
    folder, _ = box_folder(tmp_path / "box")
    serial = read_animation(folder, workers=1)
    slowed(monkeypatch, "parent")  # the forked readers surely get a file each...
    plain = mesh_formats._frame_positions
    parent = os.getpid()

    def killed_on_first_file(ref, path):
        if os.getpid() != parent:
            os.kill(os.getpid(), signal.SIGKILL)  # ...and is killed on it, as by the out-of-memory killer
        return plain(ref, path)

    monkeypatch.setattr(mesh_formats, "_frame_positions", killed_on_first_file)
    forks = record_forks(monkeypatch)
    caplog.set_level(logging.WARNING, logger="pipeline.io.parallel_read")
    with deadline(60):
        forked = read_animation(folder, workers=3)
    assert_same_animation(forked, serial)
    assert any("died" in r.getMessage() for r in caplog.records)
    assert len(forks) == 2
    assert_reaped(forks)


def record_forks(monkeypatch, fail: bool = False) -> list:
    """Pids of the readers ``read_animation`` forks (or make every fork fail)."""
    forks = []
    fork = os.fork

    def recorded_fork():
        if fail:
            raise BlockingIOError(11, "Resource temporarily unavailable")
        pid = fork()
        if pid:
            forks.append(pid)
        return pid

    monkeypatch.setattr(os, "fork", recorded_fork)
    return forks


def assert_reaped(pids):
    for pid in pids:  # no zombies, no stragglers
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)


def test_an_interrupt_kills_and_reaps_the_readers(tmp_path, monkeypatch):
    folder, _ = box_folder(tmp_path / "box")
    slowed(monkeypatch, "children", seconds=5.0)  # readers still busy when the interrupt comes
    forks = record_forks(monkeypatch)

    def interrupt(i, n):
        if i == 3:
            raise KeyboardInterrupt

    t0 = time.monotonic()
    with deadline(30), pytest.raises(KeyboardInterrupt):
        read_animation(folder, workers=3, progress=interrupt)
    assert time.monotonic() - t0 < 4.0  # killed, not waited for (each would sleep 5 s)
    assert len(forks) == 2
    assert_reaped(forks)


def test_when_fork_fails_this_process_reads_everything(tmp_path, monkeypatch):
    folder, _ = box_folder(tmp_path / "box")
    serial = read_animation(folder, workers=1)
    record_forks(monkeypatch, fail=True)
    assert_same_animation(read_animation(folder, workers=3), serial)


def test_a_worker_exception_other_than_input_error_is_raised_as_serially(tmp_path, monkeypatch):
    folder, _ = box_folder(tmp_path / "box")
    plain = mesh_formats._frame_positions

    def broken(ref, path):
        if path.name == "f07.off":
            raise RuntimeError(f"internal problem with {path.name}")
        return plain(ref, path)

    monkeypatch.setattr(mesh_formats, "_frame_positions", broken)
    for workers in (1, 2):
        with deadline(60), pytest.raises(RuntimeError, match=r"internal problem with f07\.off"):
            read_animation(folder, workers=workers)


# --------------------------------------------------------------------------------------------
# lazy imports
# --------------------------------------------------------------------------------------------

def test_lazy_names_of_nearrigid_resolve():
    from nearrigid import articulated_animation as a  # noqa: F401  (the spelling tests use)
    from nearrigid.testing.compare import adjusted_rand_index
    from nearrigid.testing.synthetic import SyntheticAnimation, articulated_animation, two_bone_bend
    from nearrigid.transfer.transfer import DeformationTransfer

    assert a is articulated_animation
    assert nearrigid.articulated_animation is articulated_animation
    assert nearrigid.SyntheticAnimation is SyntheticAnimation
    assert nearrigid.two_bone_bend is two_bone_bend
    assert nearrigid.DeformationTransfer is DeformationTransfer
    assert nearrigid.adjusted_rand_index is adjusted_rand_index
    assert nearrigid.transfer is sys.modules["nearrigid.transfer"]  # the subpackage, never a function
    for name in nearrigid.__all__:
        assert getattr(nearrigid, name) is not None, name
    assert set(nearrigid.__all__) <= set(dir(nearrigid))
    namespace = {}
    exec("from nearrigid import *", namespace)
    assert set(nearrigid.__all__) <= set(namespace)


def test_unknown_attribute_of_nearrigid_raises_attribute_error():
    with pytest.raises(AttributeError, match="module 'nearrigid' has no attribute 'no_such_thing'"):
        nearrigid.no_such_thing  # noqa: B018
    assert not hasattr(nearrigid, "synthetic_animation")
    with pytest.raises(ImportError):
        exec("from nearrigid import no_such_thing", {})


def _modules_after(code: str) -> set:
    """``sys.modules`` of a fresh interpreter after running ``code``."""
    probe = code + "\nimport sys; print(' '.join(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.split())


def test_start_up_does_not_import_what_segment_never_uses():
    loaded = _modules_after("import nearrigid, pipeline.run, pipeline.io.outputs, pipeline.io.readers")
    assert "nearrigid.paper.segment" in loaded and "pipeline.io.readers" in loaded
    for unused in ("nearrigid.testing.synthetic", "scipy.ndimage", "nearrigid.transfer.transfer", "pipeline.batch"):
        assert unused not in loaded, unused
    parsed = _modules_after("from pipeline.cli import build_parser, _command_in\n"
                            "argv = ['segment', 'in', '-o', 'out']\n"
                            "build_parser(only=_command_in(argv)).parse_args(argv)")
    assert "pipeline.batch" not in parsed and "importlib.metadata" not in parsed


def test_every_command_and_its_options_still_in_help():
    def cli(*args):
        return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)

    top = cli("--help")
    assert top.returncode == 0
    for name in ("segment", "info", "render", "view", "transfer", "batch"):
        assert f"    {name} " in top.stdout, name
    batch = cli("--debug", "batch", "--help")
    assert batch.returncode == 0 and "--manifest" in batch.stdout and "--jobs" in batch.stdout
    version = cli("--version")
    assert version.returncode == 0 and version.stdout.startswith("nearrigid ") and version.stdout.split()[1][0].isdigit()
    wrong = cli("segmnt", "x")
    assert wrong.returncode == 2 and "invalid choice: 'segmnt'" in wrong.stderr


def test_report_reuses_the_written_vertex_parts(tmp_path):
    import json

    from nearrigid.testing.synthetic import articulated_animation
    from pipeline.animation import Animation
    from pipeline.io.outputs import write_results
    from pipeline.report import build_report
    from pipeline.run import PipelineParams, segment_animation

    syn = articulated_animation("two_bone", n_frames=4, target_faces=400, seed=3)
    anim = Animation(syn.frames, syn.faces, source="two_bone")
    params = PipelineParams()
    result = segment_animation(anim, params)
    out = write_results(tmp_path / "out", anim, result, params)
    written = json.loads((out / "report.json").read_text())
    computed = build_report(anim, result, params)
    assert result.n_parts >= 2
    assert [p["vertices"] for p in written["parts"]] == [p["vertices"] for p in computed["parts"]]
    with np.load(out / "rigid.npz") as z:
        counts = np.bincount(z["vertex_part"][z["vertex_part"] >= 0], minlength=result.n_parts)
    assert counts.tolist() == [p["vertices"] for p in written["parts"]]

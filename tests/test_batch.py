"""``nearrigid batch`` (pipeline.batch): same results as ``segment``, resume, failure isolation,
interruption, the local pool and a Dask ``LocalCluster``.

Tiny synthetic animations (6 frames, ~1000 faces) as ``.npz`` files and OBJ folders; one corrupt
``.npz`` and one OBJ folder whose last frame has an extra vertex.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import batch
from pipeline.batch import items as batch_items
from pipeline.cli import main
from pipeline.errors import InputError
from pipeline.io.atomic import staging_dir
from pipeline.io.outputs import REQUIRED_FILES, load_results
from pipeline.io.writers import write_animation

ROOT = Path(__file__).resolve().parents[1]
GOOD = ("quadruped", "chain", "two_bone", "chain_obj", "walk")
BAD = ("corrupt", "mismatch")


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def make_tree(root: Path) -> Path:
    """Five good animations (npz and OBJ folders, one nested), a corrupt npz and a mismatched folder."""
    from nearrigid.testing.synthetic import articulated_animation

    root.mkdir(parents=True)
    for seed, shape in enumerate(("quadruped", "chain", "two_bone")):
        s = articulated_animation(shape, n_frames=6, target_faces=1000, seed=seed)
        write_animation(root / f"{shape}.npz", s.frames, s.faces, fmt="npz")
    s = articulated_animation("chain", n_frames=6, target_faces=1000, seed=7, n_bones=3)
    write_animation(root / "deep" / "chain_obj", s.frames, s.faces)
    s = articulated_animation("quadruped", n_frames=6, target_faces=1000, seed=3)
    write_animation(root / "walk", s.frames, s.faces)
    (root / "walk" / "README.txt").write_text("not a mesh: ignored\n")
    good = (root / "chain.npz").read_bytes()
    (root / "corrupt.npz").write_bytes(good[: len(good) // 2])  # cut off half way
    s = articulated_animation("two_bone", n_frames=4, target_faces=800, seed=1)
    write_animation(root / "mismatch", s.frames, s.faces)
    last = root / "mismatch" / "0003.obj"
    last.write_text("v 0 0 0\n" + last.read_text())  # one vertex too many, every face index shifted
    return root


def item_input(data: Path, name: str) -> Path:
    return {"chain_obj": data / "deep" / "chain_obj", "walk": data / "walk",
            "mismatch": data / "mismatch"}.get(name, data / f"{name}.npz")


def summary_of(out: Path) -> dict:
    return json.loads((out / batch.SUMMARY_NAME).read_text())


def statuses(out: Path) -> dict:
    return {o["name"]: o["status"] for o in summary_of(out)["items"]}


def assert_same_results(a: Path, b: Path):
    """Two result folders hold the same segmentation: every array equal, the PLY byte for byte."""
    files = sorted((set(REQUIRED_FILES) | {"coarse.npz"}) - {"report.json"})
    for f in files:
        assert (a / f).exists() == (b / f).exists(), f
        if not (a / f).exists():
            continue
        if f.endswith(".npz"):
            with np.load(a / f) as za, np.load(b / f) as zb:
                assert sorted(za.files) == sorted(zb.files), f
                for k in za.files:
                    if za[k].dtype.kind == "f":
                        np.testing.assert_allclose(za[k], zb[k], rtol=1e-12, atol=1e-12, err_msg=f"{f}:{k}")
                    else:
                        np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{f}:{k}")
        else:
            assert (a / f).read_bytes() == (b / f).read_bytes(), f
    ra, rb = (json.loads((d / "report.json").read_text()) for d in (a, b))
    for key in ("parameters", "n_parts", "parts", "coarse", "segmentation"):
        assert ra[key] == rb[key], key
    np.testing.assert_allclose(ra["rigidity_error"], rb["rigidity_error"], rtol=1e-12)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_tree(tmp_path_factory.mktemp("batch") / "data")


@pytest.fixture(scope="module")
def manifest(data) -> Path:
    # The walk item runs coarse-to-fine (600 faces) so coarse.npz is compared too.
    path = data.parent / "batch.toml"
    path.write_text('[defaults]\ngamma = 0.1\n\n[[item]]\ninput = "data/walk"\nname = "walk"\ntarget_faces = 600\n')
    return path


@pytest.fixture(scope="module")
def first_run(data, manifest, tmp_path_factory):
    """The whole tree on a 2-worker pool (``walk`` from the manifest), stdout and stderr captured."""
    out = tmp_path_factory.mktemp("first") / "out"
    argv = ["batch", str(data / "quadruped.npz"), str(data / "chain.npz"), str(data / "two_bone.npz"),
            str(data / "deep"), str(data / "corrupt.npz"), str(data / "mismatch"), "--manifest", str(manifest),
            "-o", str(out), "--jobs", "2"]
    proc = subprocess.run([sys.executable, "-m", "pipeline.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return out, proc


@pytest.fixture(scope="module")
def segment_reference(data, tmp_path_factory):
    """``nearrigid segment`` on every good item, in this process."""
    ref = tmp_path_factory.mktemp("segment")
    for name in GOOD:
        extra = ["--target-faces", "600"] if name == "walk" else []
        assert main(["segment", str(item_input(data, name)), "-o", str(ref / name), "-q", *extra]) == 0
    return ref


# ------------------------------------------------------------------------------ results and failures


def test_batch_equals_segment_and_reports_the_bad_items(first_run, segment_reference, data):
    out, proc = first_run
    assert proc.returncode == 2, proc.stderr
    st = statuses(out)
    assert st == {**{g: "done" for g in GOOD}, **{b: "failed" for b in BAD}}
    for name in GOOD:
        assert_same_results(out / name, segment_reference / name)
        rep = json.loads((out / name / "report.json").read_text())
        assert rep["batch"]["name"] == name and len(rep["batch"]["hash"]) == 64
        assert rep["command"][:2] == ["nearrigid", "batch"]
    assert load_results(out / "walk").coarse is not None  # the per-item target_faces reached the item
    for name in BAD:
        assert not (out / name).exists()
    items = {o["name"]: o for o in summary_of(out)["items"]}
    assert items["corrupt"]["error_kind"] == "input"
    assert str(data / "corrupt.npz") in items["corrupt"]["error"] and "npz" in items["corrupt"]["error"]
    assert items["mismatch"]["error"].startswith(str(data / "mismatch" / "0003.obj"))
    assert "vertices" in items["mismatch"]["error"]
    # One line per finished item on stderr, the table and the counts on stdout.
    for name in GOOD + BAD:
        assert f" {name}: " in proc.stderr, name
    assert "FAILED   corrupt" in proc.stderr and "Traceback" not in proc.stderr
    assert "7 items: 5 done, 0 skipped (unchanged), 2 failed" in proc.stdout
    assert [line.split()[0] for line in proc.stdout.splitlines()[1:8]] == list(statuses(out))
    assert leftovers(out) == []


def test_workers_are_limited_to_one_thread_each(first_run):
    out, _ = first_run
    summary = summary_of(out)
    threads = batch.worker_threads(2)
    assert summary["backend"] == {"kind": "local", "jobs": 2, "threads_per_worker": threads}
    pids = set()
    for o in summary["items"]:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            want = os.environ.get(var, str(threads))
            assert o["worker"]["threads"][var] == want, (o["name"], var)
        pids.add(o["worker"]["pid"])
    assert len(pids) == 2 and os.getpid() not in pids  # two worker processes did the work
    assert threads == max(1, len(os.sched_getaffinity(0)) // 2)


def test_in_process_run_gives_the_same_results(data, first_run, tmp_path, capsys):
    # --jobs 0: this process, its own BLAS threads; the pool's workers ran with one thread each.
    out, _ = first_run
    code, stdout, _ = run(capsys, "batch", data / "two_bone.npz", data / "deep", "-o", tmp_path / "out", "--jobs", "0")
    assert code == 0 and "2 items: 2 done" in stdout
    for name in ("two_bone", "chain_obj"):
        assert_same_results(tmp_path / "out" / name, out / name)


# ------------------------------------------------------------------------------ resume


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def fingerprint(out: Path, names) -> dict:
    return {n: ((out / n / "report.json").stat().st_mtime_ns, json.loads((out / n / "report.json").read_text())["created"])
            for n in names}


def test_rerun_skips_done_items_and_a_changed_input_recomputes_only_it(first_run, data, manifest, tmp_path, capsys):
    src, _ = first_run
    work = tmp_path / "data"
    shutil.copytree(data, work)
    man = tmp_path / "batch.toml"
    man.write_text(manifest.read_text())
    out = tmp_path / "out"
    shutil.copytree(src, out)
    inputs = [work / "quadruped.npz", work / "chain.npz", work / "two_bone.npz", work / "deep"]
    before = fingerprint(out, GOOD)

    code, stdout, stderr = run(capsys, "batch", *inputs, "--manifest", man, "-o", out, "--jobs", "0")
    assert code == 0, stderr
    assert set(statuses(out).values()) == {"skipped"} and len(statuses(out)) == len(GOOD)
    assert fingerprint(out, GOOD) == before  # nothing rewritten
    assert f"{len(GOOD)} of {len(GOOD)} items unchanged" in stderr and "0 done, 5 skipped" in stdout

    # Touching without changing the bytes is not a change (content hash); new bytes are.
    os.utime(work / "two_bone.npz", ns=(1, 1))
    from nearrigid.testing.synthetic import articulated_animation

    s = articulated_animation("chain", n_frames=6, target_faces=1000, seed=11)
    write_animation(work / "chain.npz", s.frames, s.faces, fmt="npz")
    # The copied results were computed from data/chain.npz, which is still there and not this
    # input: another input of the same name, whose results are not replaced.
    code, stdout, stderr = run(capsys, "batch", *inputs, "--manifest", man, "-o", out, "--jobs", "0")
    assert code == 2 and statuses(out)["chain"] == "failed"
    assert f"holds the results of {os.path.realpath(data / 'chain.npz')}, not of {work / 'chain.npz'}" in stderr
    assert fingerprint(out, GOOD) == before
    # Once removed, the folder is this input's; new bytes of it then recompute it.
    shutil.rmtree(out / "chain")
    assert run(capsys, "batch", work / "chain.npz", "-o", out, "--jobs", "0", "-q")[0] == 0
    write_animation(work / "chain.npz", s.frames[:5], s.faces, fmt="npz")
    code, stdout, stderr = run(capsys, "batch", *inputs, "--manifest", man, "-o", out, "--jobs", "0")
    assert code == 0, stderr
    assert statuses(out) == {**{g: "skipped" for g in GOOD}, "chain": "done"}
    after = fingerprint(out, GOOD)
    assert after["chain"] != before["chain"]
    assert {k: v for k, v in after.items() if k != "chain"} == {k: v for k, v in before.items() if k != "chain"}
    assert "(input changed)" in stderr
    np.testing.assert_allclose(load_results(out / "chain").reference, s.frames[0], rtol=0, atol=1e-5)

    # A changed parameter of one manifest item recomputes that item only.
    man.write_text(man.read_text().replace("target_faces = 600", "target_faces = 500"))
    code, _, stderr = run(capsys, "batch", *inputs, "--manifest", man, "-o", out, "--jobs", "0")
    assert code == 0
    assert statuses(out) == {**{g: "skipped" for g in GOOD}, "walk": "done"} and "(parameters changed)" in stderr
    assert json.loads((out / "walk" / "report.json").read_text())["parameters"]["target_faces"] == 500
    # --force recomputes everything.
    code, _, _ = run(capsys, "batch", *inputs, "--manifest", man, "-o", out, "--jobs", "0", "--force", "-q")
    assert code == 0 and set(statuses(out).values()) == {"done"}


def test_incomplete_or_foreign_item_folders(data, tmp_path, capsys):
    out = tmp_path / "out"
    assert run(capsys, "batch", data / "two_bone.npz", data / "chain.npz", "-o", out, "-j", "0", "-q")[0] == 0
    (out / "two_bone" / "rigid.npz").unlink()  # damaged by hand: recomputed
    shutil.rmtree(out / "chain")
    (out / "chain").mkdir()
    (out / "chain" / "notes.txt").write_text("mine")  # not results: never deleted, the item fails
    code, _, err = run(capsys, "batch", data / "two_bone.npz", data / "chain.npz", "-o", out, "-j", "0")
    assert code == 2
    assert statuses(out) == {"two_bone": "done", "chain": "failed"}
    assert "(incomplete)" in err and "no report.json" in err
    assert (out / "chain" / "notes.txt").read_text() == "mine"


def test_failed_write_leaves_no_half_item_and_keeps_old_results(data, tmp_path, capsys, monkeypatch):
    import pipeline.io.outputs

    out = tmp_path / "out"
    assert run(capsys, "batch", data / "two_bone.npz", "-o", out, "-j", "0", "-q")[0] == 0
    old = (out / "two_bone" / "report.json").read_bytes()
    real = pipeline.io.outputs.write_npz
    calls = []

    def fail_second(path, arrays, *a, **k):  # rigid.npz is written, deformation.npz fails
        calls.append(Path(path).name)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        return real(path, arrays, *a, **k)

    monkeypatch.setattr(pipeline.io.outputs, "write_npz", fail_second)
    code, _, err = run(capsys, "batch", data / "two_bone.npz", "-o", out, "-j", "0", "--force", "--gamma", "0.3")
    assert code == 3 and "No space left on device" in err and calls == ["rigid.npz", "deformation.npz"]
    assert (out / "two_bone" / "report.json").read_bytes() == old  # the earlier results, complete
    assert load_results(out / "two_bone").n_parts >= 1 and leftovers(out) == []
    # Never-computed item: a failure while writing leaves no folder at all.
    calls.clear()
    code, _, _ = run(capsys, "batch", data / "chain.npz", "-o", out, "-j", "0", "-q")
    assert code == 3 and not (out / "chain").exists() and leftovers(out) == []


def test_stale_temporary_folders_of_dead_runs_are_removed(data, tmp_path, capsys):
    out = tmp_path / "out"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = out / f"two_bone.tmp-{dead.pid}-0123abcd"
    stale.mkdir(parents=True)
    (stale / "labels.npy").write_bytes(b"half")
    # A live writer's folder (it holds the lock, as every writer does): left alone.
    with staging_dir(out / "two_bone", cleanup=False) as live:
        assert run(capsys, "batch", data / "two_bone.npz", "-o", out, "-j", "0", "-q")[0] == 0
        assert not stale.exists() and live.exists()
    # Unlocked, the same folder is a dead run's, whatever the PID in its name says.
    unlocked = out / f"two_bone.tmp-{os.getpid()}-89abcdef"
    unlocked.mkdir()
    assert run(capsys, "batch", data / "two_bone.npz", "-o", out, "-j", "0", "-q", "--force")[0] == 0
    assert not unlocked.exists() and leftovers(out) == []


# ------------------------------------------------------------------------------ crashes inside items


def crashing_task(task):
    """A pool task: the ``chain`` item's worker dies outright, ``two_bone`` hits a bug."""
    import pipeline.run

    if task.name == "chain":
        os._exit(3)
    real = pipeline.run.segment_animation
    if task.name == "two_bone":
        def broken(*a, **k):
            raise RuntimeError("bug in the algorithm")

        pipeline.run.segment_animation = broken
    try:
        return batch.run_item(task)
    finally:
        pipeline.run.segment_animation = real


def test_a_dead_worker_and_an_exception_fail_only_their_items(data, first_run, tmp_path):
    ref, _ = first_run
    names = ["chain", "quadruped", "two_bone", "chain_obj"]
    items = batch.collect_items([data / "chain.npz", data / "quadruped.npz", data / "two_bone.npz", data / "deep"])
    assert [it.name for it in items] == names
    summary = batch.run_batch(items, tmp_path / "out", jobs=2, quiet=True, _task=crashing_task)
    got = {o["name"]: o for o in summary.items}
    assert {n: o["status"] for n, o in got.items()} == {"chain": "failed", "quadruped": "done", "two_bone": "failed",
                                                        "chain_obj": "done"}
    # The pool may notice the death before the exit status is known: either message is right.
    assert got["chain"]["error_kind"] == "internal"
    assert "exit code 3" in got["chain"]["error"] or "worker process died" in got["chain"]["error"]
    assert got["two_bone"]["error"] == "RuntimeError: bug in the algorithm"
    assert "Traceback" in got["two_bone"]["traceback"] and "broken" in got["two_bone"]["traceback"]
    assert summary.exit_code == 1
    for name in ("quadruped", "chain_obj"):
        assert_same_results(tmp_path / "out" / name, ref / name)
    assert not (tmp_path / "out" / "chain").exists() and not (tmp_path / "out" / "two_bone").exists()
    assert leftovers(tmp_path / "out") == []


# ------------------------------------------------------------------------------ interruption


def children_of(pid: int) -> list[int]:
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry.name))
    return kids


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.fixture(scope="module")
def interrupt_inputs(data, tmp_path_factory) -> list[Path]:
    """Good items (copies), enough that a kill after the first lands is mid-batch.

    Each takes ~0.2 s on an idle machine; with eight, a SIGINT taking effect a second late could
    find the batch finished, so there are twenty-four.
    """
    folder = tmp_path_factory.mktemp("many")
    paths = []
    for i in range(24):
        src = data / ("chain.npz", "two_bone.npz")[i % 2]
        paths.append(folder / f"anim{i}.npz")
        shutil.copyfile(src, paths[-1])
    return paths


def _default_sigint():
    # A test run launched in the background (CI scripts, `cmd &`) inherits SIGINT ignored, and
    # Python then installs no KeyboardInterrupt handler: give the batch the terminal's default.
    signal.signal(signal.SIGINT, signal.default_int_handler)


def start_batch(inputs, out) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", "batch", *map(str, inputs), "-o", str(out), "-j", "1"],
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint)


def wait_for_first_item(proc, out: Path, names, timeout=120.0) -> list[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done = [n for n in names if (out / n / "report.json").exists()]
        if done:
            return done
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.02)
    raise AssertionError("no item finished in time")


@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT"])
def test_interrupted_run_resumes_to_the_same_results(interrupt_inputs, first_run, tmp_path, capsys, how):
    ref, _ = first_run
    names = [p.stem for p in interrupt_inputs]
    out = tmp_path / "out"
    proc = start_batch(interrupt_inputs, out)
    wait_for_first_item(proc, out, names)
    workers = children_of(proc.pid)
    assert workers, "no worker processes"
    os.kill(proc.pid, getattr(signal, how))
    _, stderr = proc.communicate(timeout=60)
    done_at_kill = [n for n in names if (out / n).is_dir()]
    assert 1 <= len(done_at_kill) < len(names)  # really mid-batch
    if how == "SIGINT":
        assert proc.returncode == 130 and "interrupted" in stderr and "Traceback" not in stderr
        st = statuses(out)
        assert set(st.values()) <= {"done", "interrupted", "pending"} and "pending" in st.values()
        assert leftovers(out) == []  # the running item's worker removed its temporary folder
    else:
        assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 10
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(alive(w) for w in workers), "workers outlived the batch"
    # An orphaned worker did not go on to finish (write) the item it was running.
    assert [n for n in names if (out / n).is_dir()] == done_at_kill
    for n in done_at_kill:  # every item folder present is complete
        load_results(out / n)

    code, stdout, stderr = run(capsys, "batch", *interrupt_inputs, "-o", out, "-j", "1")
    assert code == 0, stderr
    st = statuses(out)
    assert all(st[n] == "skipped" for n in done_at_kill) and all(st[n] == "done" for n in names if n not in done_at_kill)
    for i, n in enumerate(names):
        assert_same_results(out / n, ref / ("chain", "two_bone")[i % 2])
    assert leftovers(out) == []


# ------------------------------------------------------------------------------ Dask


def test_dask_local_cluster_gives_the_same_labels(data, manifest, first_run, tmp_path):
    import dask  # the `cluster` extra, installed with `test`
    import distributed

    ref, _ = first_run
    items = batch.collect_items([data / "chain.npz", data / "deep", data / "corrupt.npz"], manifest=manifest)
    # Separate worker processes: tasks and outcomes cross a process boundary as on a real cluster.
    # No retries of a task whose worker died, so the dead-worker case below stays quick.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                     dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        summary = batch.run_batch(items, tmp_path / "out", scheduler=cluster.scheduler_address, quiet=True)
        assert {o["name"]: o["status"] for o in summary.items} == {"chain": "done", "chain_obj": "done",
                                                                   "corrupt": "failed", "walk": "done"}
        assert summary.exit_code == 2 and summary.summary["backend"]["workers"] == 1
        assert all(o["worker"]["pid"] != os.getpid() for o in summary.items if o["status"] == "done")
        for name in ("chain", "chain_obj", "walk"):
            np.testing.assert_array_equal(load_results(tmp_path / "out" / name).labels, load_results(ref / name).labels)
            assert_same_results(tmp_path / "out" / name, ref / name)
        # Same resume semantics: a second run on the cluster skips the done items.
        again = batch.run_batch(items, tmp_path / "out", scheduler=cluster.scheduler_address, quiet=True)
        assert {o["name"]: o["status"] for o in again.items} == {"chain": "skipped", "chain_obj": "skipped",
                                                                 "corrupt": "failed", "walk": "skipped"}
        # Same failure semantics: a worker that dies and an exception fail only their items.
        crash = batch.collect_items([data / "chain.npz", data / "quadruped.npz", data / "two_bone.npz"])
        summary = batch.run_batch(crash, tmp_path / "crash", scheduler=cluster.scheduler_address, quiet=True,
                                  _task=crashing_task)
        got = {o["name"]: o for o in summary.items}
        assert {n: o["status"] for n, o in got.items()} == {"chain": "failed", "quadruped": "done", "two_bone": "failed"}, got
        assert "KilledWorker" in got["chain"]["error"] and "alone" in got["chain"]["error"] and got["two_bone"]["error"] == "RuntimeError: bug in the algorithm"
        assert summary.exit_code == 1


def test_unreachable_scheduler_is_one_line(data, tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a free loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    import dask
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        code, _, err = run(capsys, "batch", data / "chain.npz", "-o", tmp_path / "out", "--scheduler",
                           f"tcp://127.0.0.1:{port}", "-q")
    assert code == 2 and err.count("\n") == 1 and f"tcp://127.0.0.1:{port}" in err and "Dask scheduler" in err


# ------------------------------------------------------------------------------ items, names, manifest


def test_tree_search_names_and_skips(data, tmp_path):
    found = batch.find_animations(data)
    rel = {"__".join(r): tuple(Path(p).name for p in inputs) for inputs, r in found}
    assert set(rel) == {"chain", "corrupt", "quadruped", "two_bone", "deep__chain_obj", "walk", "mismatch"}
    assert rel["walk"] == ("walk",)  # the folder itself: its README.txt is not a frame
    # A result folder, hidden folders and OUTROOT inside the tree are not searched.
    tree = tmp_path / "tree"
    shutil.copytree(data / "deep", tree / "deep")
    shutil.copytree(data / "walk", tree / ".hidden" / "walk")
    (tree / "out" / "x").mkdir(parents=True)
    shutil.copyfile(data / "chain.npz", tree / "out" / "x" / "chain.npz")
    (tree / "res").mkdir()
    for f in ("report.json", "labels.npy", "rigid.npz"):
        (tree / "res" / f).write_text("{}")
    items = batch.collect_items([tree], outroot=tree / "out")
    assert [it.name for it in items] == ["deep__chain_obj"]


def test_names_are_safe_unique_and_deterministic(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "run 1.npz").write_bytes(b"x")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "run_1.npz").write_bytes(b"x")
    paths = [tmp_path / "b" / "run 1.npz", tmp_path / "c" / "run_1.npz", tmp_path / "a" / "run 1.npz"]
    names = {str(it.inputs[0]): it.name for it in batch.collect_items(paths)}
    # Colliding names are the paths below the inputs' common folder, whatever the order.
    assert names == {str(paths[0]): "b__run_1", str(paths[1]): "c__run_1", str(paths[2]): "a__run_1"}
    again = {str(it.inputs[0]): it.name for it in batch.collect_items(paths[::-1])}
    assert again == names
    assert {it.name for it in batch.collect_items(paths[:1])} == {"run_1"}  # alone: its own name
    assert batch_items._safe_name("../we!rd name") == "we_rd_name" and batch_items._safe_name("...") == "item"
    long = batch_items._safe_name("x" * 300)
    assert len(long) <= 96 and long != batch_items._safe_name("x" * 301)
    # The same animation reached twice is one item.
    assert len(batch.collect_items([tmp_path / "a", tmp_path / "a" / "run 1.npz"])) == 1


def test_pc2_next_to_its_mesh_is_one_item(tmp_path):
    (tmp_path / "anim.pc2").write_bytes(b"x")
    (tmp_path / "anim.obj").write_text("v 0 0 0\n")
    (tmp_path / "other.obj").write_text("v 0 0 0\n")
    found = batch.find_animations(tmp_path)
    assert [(tuple(Path(p).name for p in i), r) for i, r in found] == [(("other.obj",), ()),
                                                                       (("anim.pc2", "anim.obj"), ("anim",))]
    [item] = batch.collect_items([tmp_path / "anim.pc2"])
    assert item.name == "anim" and [Path(p).name for p in item.inputs] == ["anim.pc2", "anim.obj"]


def test_manifest_precedence_and_errors(data, tmp_path):
    shutil.copytree(data / "deep", tmp_path / "tree" / "deep")
    shutil.copyfile(data / "chain.npz", tmp_path / "tree" / "b.npz")
    man = tmp_path / "m.toml"
    # Relative paths are relative to the manifest; a named tree prefixes its items' names.
    man.write_text(f'[defaults]\ngamma = 0.3\nalpha = 0.25\npart_meshes = true\n\n'
                   f'[[item]]\ninput = "{data / "chain.npz"}"\nname = "c"\ngamma = 0.05\n\n'
                   f'[[item]]\ninput = "tree"\nname = "t"\n\n'
                   f'[[item]]\ninput = "tree/deep"\nname = "one"\nsmooth = false\n')
    items = {it.name: it for it in batch.collect_items([data / "two_bone.npz"], manifest=man,
                                                      overrides={"alpha": 0.75, "gamma": 0.2})}
    assert list(items) == ["two_bone", "c", "t__b", "t__deep__chain_obj", "one"]
    assert items["t__b"].inputs == (str(tmp_path / "tree" / "b.npz"),)
    assert (items["c"].params.segment.gamma, items["c"].params.segment.alpha, items["c"].part_meshes) == (0.05, 0.75, True)
    assert (items["two_bone"].params.segment.gamma, items["t__b"].params.segment.gamma) == (0.2, 0.2)
    assert items["one"].params.segment.smooth is False and items["t__deep__chain_obj"].params.segment.smooth is True
    for text, needle in [('[[item]]\ninput = "x.npz"\ngama = 1\n', "unknown parameter 'gama'"),
                         ('[[item]]\ninput = "x.npz"\ntarget_faces = 1.5\n', "target_faces = 1.5: expected int"),
                         ('[[item]]\ninput = 3\n', 'needs input = "path"'),
                         ('[[item]]\ninput = "x.npz"\nname = "a/b"\n', "not a safe folder name"),
                         ('[defaults]\ndelta = 2.0\n', "delta=2.0"),
                         ('[item]\ninput = "x"\n', "[[item]] tables"),
                         ('[[items]]\n', "unknown top-level key"),
                         ("[[item]\n", "not valid TOML")]:
        man.write_text(text)
        with pytest.raises(InputError, match=None) as info:
            batch.collect_items([], manifest=man)
        assert str(man) in str(info.value) and needle in str(info.value), (text, str(info.value))
    man.write_text(batch.MANIFEST_EXAMPLE)  # the example in --help is a valid manifest
    defaults, entries = batch.read_manifest(man)
    assert defaults == {"target_faces": 3000, "gamma": 0.12, "part_meshes": False}
    assert [e["input"] for e in entries] == [(str(tmp_path / "horse-gallop"),),
                                             (str(tmp_path / "run.pc2"), str(tmp_path / "run.obj"))]
    assert entries[0]["params"] == {"gamma": 0.2} and entries[0]["reference"] == str(tmp_path / "horse-gallop.obj")
    man.write_text(f'[[item]]\ninput = "{tmp_path / "missing.npz"}"\n')
    with pytest.raises(InputError, match="no such file or folder"):
        batch.collect_items([], manifest=man)


def test_hash_follows_content_parameters_and_names(data, tmp_path):
    shutil.copytree(data / "deep" / "chain_obj", tmp_path / "a")
    [item] = batch.collect_items([tmp_path / "a"])
    h0 = batch.item_hash(item)
    assert [p.name for p in batch.item_files(item)] == [f"{t:04d}.obj" for t in range(6)]
    os.utime(tmp_path / "a" / "0003.obj", ns=(5, 5))
    assert batch.item_hash(item) == h0
    other = batch.collect_items([tmp_path / "a"], overrides={"epsilon": 1.5})[0]
    h1 = batch.item_hash(other)
    assert h1["input_hash"] == h0["input_hash"] and h1["params_hash"] != h0["params_hash"] and h1["hash"] != h0["hash"]
    with open(tmp_path / "a" / "0003.obj", "a") as f:
        f.write("# a comment changes the bytes\n")
    h2 = batch.item_hash(item)
    assert h2["input_hash"] != h0["input_hash"] and h2["params_hash"] == h0["params_hash"]
    os.rename(tmp_path / "a" / "0005.obj", tmp_path / "a" / "0009.obj")
    assert batch.item_hash(item)["input_hash"] != h2["input_hash"]
    # The same bytes elsewhere hash the same (moving a data tree keeps its results).
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    assert batch.item_hash(batch.collect_items([tmp_path / "b"])[0])["hash"] == batch.item_hash(item)["hash"]


def test_hash_follows_the_refinement_parameters_and_the_code(data, tmp_path, monkeypatch):
    from pipeline.batch import resume

    [item] = batch.collect_items([data / "chain.npz"])
    h0 = batch.item_hash(item)
    lam = batch.collect_items([data / "chain.npz"], overrides={"lam": 0.25})[0]
    assert batch.item_hash(lam)["params_hash"] != h0["params_hash"]
    # A changed source (a default, a constant) is a changed fingerprint: every item runs again.
    assert len(batch.code_fingerprint()) == 64 and json.loads(batch.params_json(item))["code"] == batch.code_fingerprint()
    monkeypatch.setattr(resume, "_FINGERPRINT", ["0" * 64])
    h1 = batch.item_hash(item)
    assert h1["input_hash"] == h0["input_hash"] and h1["params_hash"] != h0["params_hash"]


def test_the_code_fingerprint_covers_the_algorithm_and_the_segment_path(tmp_path, monkeypatch):
    import nearrigid
    from pipeline.batch import resume

    src = tmp_path / "src"
    shutil.copytree(Path(nearrigid.__file__).parent, src / "nearrigid", ignore=shutil.ignore_patterns("__pycache__"))
    (src / "pipeline" / "batch").mkdir(parents=True)
    for m in resume.SEGMENT_PATH:
        (src / "pipeline" / m).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / "pipeline" / m, src / "pipeline" / m)

    def fingerprint():
        monkeypatch.setattr(resume, "_FINGERPRINT", [])
        monkeypatch.setattr(nearrigid, "__file__", str(src / "nearrigid" / "__init__.py"))
        monkeypatch.setattr(resume, "__file__", str(src / "pipeline" / "batch" / "resume.py"))
        return resume.code_fingerprint()

    f0 = fingerprint()
    assert f0 == fingerprint()
    constants = src / "nearrigid" / "constants.py"
    constants.write_text(constants.read_text() + "\n# changed\n")
    f1 = fingerprint()
    run_py = src / "pipeline" / "run.py"
    run_py.write_text(run_py.read_text() + "\n# changed\n")
    assert len({f0, f1, fingerprint()}) == 3


# ------------------------------------------------------------------------------ command line


def test_cli_help_usage_and_dry_run(data, tmp_path, capsys):
    from pipeline.io.readers import MESH_EXTENSIONS

    assert batch.MESH_EXTENSIONS == MESH_EXTENSIONS
    code, out, _ = run(capsys, "batch", "--help")
    assert code == 0 and "examples:" in out and "nearrigid batch " in out and "[[item]]" in out and "--scheduler" in out
    code, _, err = run(capsys, "batch", "-o", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1 and "no inputs" in err
    code, _, err = run(capsys, "batch", tmp_path / "nope", "-o", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1 and "nope: no such file or folder" in err
    code, _, err = run(capsys, "batch", data, "-o", tmp_path / "out", "--jobs", "-1")
    assert code == 2 and "0 or more" in err
    code, _, err = run(capsys, "batch", data / "deep", "-o", data / "deep")
    assert code == 2 and "is the input folder" in err
    (tmp_path / "file").write_text("x")
    code, _, err = run(capsys, "batch", data / "chain.npz", "-o", tmp_path / "file")
    assert code == 2 and "not a folder" in err
    code, out, _ = run(capsys, "batch", data / "chain.npz", data / "deep", "-o", tmp_path / "out", "--dry-run")
    assert code == 0 and not (tmp_path / "out").exists()
    assert out.splitlines()[0].split()[:3] == ["chain", "run", "(new)"] and "chain_obj" in out


def test_quiet_prints_only_the_failures(data, tmp_path, capsys):
    code, out, err = run(capsys, "batch", data / "two_bone.npz", data / "corrupt.npz", "-o", tmp_path / "out",
                         "-j", "0", "-q")
    assert code == 2 and out == ""
    assert err.splitlines() == [f"nearrigid: error: corrupt: {summary_of(tmp_path / 'out')['items'][1]['error']}"]

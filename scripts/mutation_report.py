"""Book-keeping of scripts/mutation around mutmut 3 (``mutants/**/*.meta``).

Called by scripts/mutation:

- ``--generate``: make the mutants of every module in pyproject.toml's only_mutate without
  running any test (mutmut's own generation step; a sample is drawn from its mutant names);
- ``--snapshot`` / ``--restore``: keep verdicts across a run. mutmut 3.10 resets every verdict of
  a function that an edited test file used to cover; tests here are only ever added or made
  stricter, so a kill stays a kill while the function's source (its hash in the meta) is
  unchanged, and a mutant the run did not test keeps its last verdict (survivors are re-tested
  by every run naming their module). A function whose source changed keeps nothing;
- ``--pending``: the mutants to run (no verdict, surviving, no covering test), all of them or
  those of a seeded sample;
- the report (default): scripts/bench_results/mutation.md, the score per module,
  killed / (killed + survived), and the same without the survivors shown equivalent
  (scripts/mutation_verdicts.tsv), the sample's scores with a 95 % Wilson interval, every
  survivor with its diff and its review, and scripts/mutation_notes.txt.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import json
import math
import random
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTANTS = ROOT / "mutants" / "nearrigid"
SNAPSHOT = ROOT / "mutants" / "verdicts-kept.json"
VERDICTS = ROOT / "scripts" / "mutation_verdicts.tsv"
NOTES = ROOT / "scripts" / "mutation_notes.txt"
# mutmut 3 exit codes of a mutant's test run (mutmut.stats.status_by_exit_code); -9 / -15: the
# worker killed after its CPU limit.
KILLED = {1, 3}
SURVIVED = {0, 5}
NO_TESTS = {33}
TIMEOUT = {36, 24, -24, 152, 255, -9, -15}
Z95 = 1.959963984540054


def _metas() -> dict:
    """``{module: meta file}``, the module named by its path under nearrigid/ without ``.py`` (e.g. ``refinement/energy``)."""
    return {m.relative_to(MUTANTS).as_posix()[: -len(".py.meta")]: m for m in sorted(MUTANTS.rglob("*.py.meta"))}


def _load(meta: Path) -> dict:
    return json.loads(meta.read_text())


def _function(key: str) -> str:
    """Mangled function name of mutant ``nearrigid.module.x_name__mutmut_N`` (its meta hash key)."""
    return key.rsplit(".", 1)[-1].rsplit("__mutmut_", 1)[0]


def _kind(code) -> str:
    if code is None:
        return "not run"
    if code in KILLED:
        return "killed"
    if code in SURVIVED:
        return "survived"
    if code in NO_TESTS:
        return "no tests"
    if code in TIMEOUT:
        return "timeout"
    return f"exit {code}"


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k / n`` (``(0, 1)`` when ``n`` is 0)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z / d * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def generate() -> None:
    """mutmut's mutant generation alone (the first step of ``mutmut run``), no test run."""
    import os

    os.chdir(ROOT)
    from mutmut import __main__ as mm
    from mutmut.configuration import config, get_mutants_dir

    mm.set_mutant_under_test("mutant_generation")
    config()
    os.makedirs(get_mutants_dir(), exist_ok=True)
    mm.copy_src_dir()
    mm.copy_also_copy_files()
    mm.setup_source_paths()
    mm.store_lines_covered_by_tests()
    mm.create_mutants(2)


def snapshot() -> None:
    """Add the current verdicts to SNAPSHOT, with their function's hash."""
    kept = json.loads(SNAPSHOT.read_text()) if SNAPSHOT.is_file() else {}
    for module, meta in _metas().items():
        data = _load(meta)
        hashes = data.get("hash_by_function_name", {})
        old = kept.get(module, {})
        codes = {k: v for k, v in old.items() if hashes.get(_function(k)) == v[1]}
        for key, code in data.get("exit_code_by_key", {}).items():
            if code is not None:
                codes[key] = [code, hashes.get(_function(key))]
        kept[module] = codes
    tmp = SNAPSHOT.with_suffix(".tmp")
    tmp.write_text(json.dumps(kept))
    tmp.replace(SNAPSHOT)


def restore() -> int:
    """Put back kept verdicts mutmut reset to None, where the function's hash is unchanged.

    Run after mutmut: a mutant it ran has its new verdict, so only mutants it did not run (of
    modules not named, or cut by the timeout) get their last verdict back; a survivor among
    them is re-tested by the next run that names its module."""
    if not SNAPSHOT.is_file():
        return 0
    kept = json.loads(SNAPSHOT.read_text())
    restored = 0
    for module, meta in _metas().items():
        data = _load(meta)
        hashes = data.get("hash_by_function_name", {})
        codes = data.get("exit_code_by_key", {})
        n = 0
        for key, (code, h) in kept.get(module, {}).items():
            if key in codes and codes[key] is None and h is not None and hashes.get(_function(key)) == h:
                codes[key] = code
                n += 1
        if n:
            tmp = meta.with_suffix(".tmp")
            tmp.write_text(json.dumps(data, indent=4))
            tmp.replace(meta)
            restored += n
    return restored


def sample(modules, n: int, seed: int) -> dict:
    """``{module: sorted mutant names}``: ``n`` per module drawn with ``random.Random(seed:module)``."""
    out = {}
    for module, meta in _metas().items():
        if modules and module not in modules:
            continue
        keys = sorted(_load(meta).get("exit_code_by_key", {}))
        out[module] = sorted(random.Random(f"{seed}:{module}").sample(keys, min(n, len(keys))))
    return out


def pending(modules, chosen=None, retest=(), timeouts=False) -> list:
    """The mutants scripts/mutation runs: no verdict yet, surviving, without tests, named by a
    ``retest`` pattern (fnmatch; whatever their verdict, e.g. a timeout a new test now kills), and
    with ``timeouts`` every timed-out one."""
    from fnmatch import fnmatchcase

    names = []
    for module, meta in _metas().items():
        if modules and module not in modules:
            continue
        codes = _load(meta).get("exit_code_by_key", {})
        for key in (chosen[module] if chosen is not None else codes):
            code = codes.get(key)
            if (code is None or code in SURVIVED or code in NO_TESTS or (timeouts and code in TIMEOUT)
                    or any(fnmatchcase(key, p) for p in retest)):
                names.append(key)
    return names


def _functions(path: Path) -> dict:
    """Source of every function of a mutated module, by name (class methods included)."""
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    return {node.name: "\n".join(lines[node.lineno - 1:node.end_lineno]) for node in ast.walk(ast.parse(text))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}


def _diff(functions: dict, mutant: str) -> list:
    """Unified diff lines of mutant ``module.x_name__mutmut_N`` against its original function."""
    name = mutant.rsplit(".", 1)[-1]
    orig = name.rsplit("__mutmut_", 1)[0] + "__mutmut_orig"
    a, b = functions.get(orig), functions.get(name)
    if a is None or b is None:
        return ["(source not found)"]
    a = a.replace(orig, "f").splitlines()
    b = b.replace(name, "f").splitlines()
    return [line for line in difflib.unified_diff(a, b, lineterm="", n=1) if not line.startswith(("---", "+++"))]


def mutated_line(diff: list) -> str:
    """The mutant's added lines, stripped and joined: what a verdicts entry is checked against."""
    return " | ".join(line[1:].strip() for line in diff if line.startswith("+"))


def read_verdicts() -> dict:
    """``{mutant: (verdict, mutated line, why)}`` from VERDICTS (``#`` lines are comments)."""
    out = {}
    if not VERDICTS.is_file():
        return out
    for number, line in enumerate(VERDICTS.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        fields = line.split("\t")
        if len(fields) != 4 or fields[1] not in ("equivalent", "not killed"):
            sys.exit(f"{VERDICTS.name}:{number}: expected 'mutant<TAB>equivalent|not killed<TAB>line<TAB>why'")
        out[fields[0]] = (fields[1], fields[2], fields[3])
    return out


def _pct(k: int, n: int) -> str:
    return f"{100.0 * k / n:.1f}%" if n else "-"


def report(args) -> None:
    verdicts = read_verdicts()
    chosen = json.loads(Path(args.sample_file).read_text()) if args.sample_file else None
    rows = defaultdict(lambda: defaultdict(int))
    survivors = defaultdict(list)
    stale, wrong = [], []
    diffs = {}
    for module, meta in _metas().items():
        if module not in args.modules and args.modules:
            continue
        codes = _load(meta).get("exit_code_by_key", {})
        functions = _functions(MUTANTS / f"{module}.py")
        for name, code in codes.items():
            kind = _kind(code)
            rows[module][kind] += 1
            if kind == "survived":
                diff = diffs[name] = _diff(functions, name)
                v = verdicts.get(name)
                if v is not None and v[1] != mutated_line(diff):
                    stale.append(name)  # the numbers shifted: the review was of another mutant
                    v = None
                survivors[module].append((name, v[0] if v else "unreviewed"))
                rows[module][v[0] if v else "unreviewed"] += 1
            elif name in verdicts and verdicts[name][0] == "equivalent" and kind == "killed":
                wrong.append(name)
    command = f"scripts/mutation {args.command}".strip()
    lines = ["# Mutation testing of the core modules of nearrigid/ (mutmut 3, fast tests)", "",
             f"Last command: `{command}`; wall time {args.seconds} s on a shared 2-core machine; mutmut exit "
             f"code {args.rc}" + (" (cut by the timeout: partial)" if args.rc in (124, 130) else "") + ".", "",
             "Score (mutmut's raw verdicts): killed / (killed + survived). Timeouts (the mutant's tests ran past "
             "mutmut's CPU limit: an endless loop, or on this shared machine a slow survivor) are never counted "
             "as killed: *timeouts as survivors* counts them as surviving, killed / (killed + survived + "
             "timeout). *excl. equivalent*: the raw score without the survivors shown equivalent "
             "(scripts/mutation_verdicts.tsv; the review of the timeouts is in the notes below).", "",
             "| module | mutants | killed | survived | equivalent | reviewed, not killed | unreviewed | timeout "
             "| not run | no test | score | timeouts as survivors | excl. equivalent |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for module, r in sorted(rows.items()):
        k, s, e = r["killed"], r["survived"], r["equivalent"]
        other = sum(v for key, v in r.items() if key.startswith("exit "))
        total = sum(v for key, v in r.items() if key not in ("equivalent", "not killed", "unreviewed"))
        lines.append(f"| {module} | {total} | {k} | {s} | {e} | {r['not killed']} | {r['unreviewed']} | "
                     f"{r['timeout'] + other} | {r['not run']} | {r['no tests']} | {_pct(k, k + s)} | "
                     f"{_pct(k, k + s + r['timeout'] + other)} | {_pct(k, k + s - e)} |")
    if chosen is not None:
        lines += ["", f"## Sample: {args.sample_size} mutants per module, seed {args.seed}", "",
                  "Estimates of the full pass's scores from a seeded random sample, with 95 % Wilson "
                  "intervals (timeouts and mutants not reached left out).", "",
                  "| module | sampled | killed | survived | equivalent | timeout | not run | score (95 % CI) "
                  "| excl. equivalent (95 % CI) |", "|---|---|---|---|---|---|---|---|---|"]
        for module, keys in sorted(chosen.items()):
            codes = _load(MUTANTS.parent / "nearrigid" / f"{module}.py.meta").get("exit_code_by_key", {})
            kinds = [_kind(codes.get(key)) for key in keys]
            k, s = kinds.count("killed"), kinds.count("survived")
            e = sum(1 for key, kd in zip(keys, kinds) if kd == "survived"
                    and verdicts.get(key, ("",))[0] == "equivalent" and key not in stale)
            lo, hi = wilson(k, k + s)
            lo2, hi2 = wilson(k, k + s - e)
            lines.append(f"| {module} | {len(keys)} | {k} | {s} | {e} | {kinds.count('timeout')} | "
                         f"{kinds.count('not run')} | {_pct(k, k + s)} ({100 * lo:.1f}-{100 * hi:.1f}) | "
                         f"{_pct(k, k + s - e)} ({100 * lo2:.1f}-{100 * hi2:.1f}) |")
    n_table = len(lines)
    if stale:
        lines += ["", "Reviews that no longer match their mutant (the function changed; counted as unreviewed): "
                  + ", ".join(stale)]
    if wrong:
        lines += ["", "Listed as equivalent but killed (the review was wrong, or the numbers shifted): "
                  + ", ".join(wrong)]
    for verdict, title in (("unreviewed", "Surviving mutants not reviewed yet"),
                           ("not killed", "Surviving mutants reviewed, not killed (reason given)"),
                           ("equivalent", "Surviving mutants shown equivalent (reason given)")):
        group = [(module, name) for module in sorted(survivors) for name, v in survivors[module] if v == verdict]
        if not group:
            continue
        lines += ["", f"## {title}", ""]
        for _, name in group:
            lines += [f"### {name}"]
            if verdict != "unreviewed":
                lines += ["", verdicts[name][2]]
            lines += ["```diff", *diffs[name], "```", ""]
    if NOTES.is_file():
        lines += ["## Notes (tests added for survivors; equivalent mutants, explained)", "",
                  "```", NOTES.read_text().rstrip(), "```"]
    out = ROOT / "scripts" / "bench_results" / "mutation.md"
    tmp = out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(out)
    print("\n".join(lines[:n_table]))
    print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rc", type=int, default=0)
    ap.add_argument("--seconds", type=int, default=0)
    ap.add_argument("--command", default="", help="the scripts/mutation arguments, for the report")
    ap.add_argument("--generate", action="store_true", help="make the mutants, run nothing")
    ap.add_argument("--snapshot", action="store_true", help="keep the killed / timeout verdicts")
    ap.add_argument("--restore", action="store_true", help="put kept verdicts back where mutmut reset them")
    ap.add_argument("--pending", action="store_true", help="only list the mutants to run")
    ap.add_argument("--sample-size", type=int, default=0, help="draw this many mutants per module")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sample-file", help="JSON of the sampled mutants (written with --pending)")
    ap.add_argument("--retest", action="append", default=[], help="with --pending: also these mutants (fnmatch)")
    ap.add_argument("--retest-timeouts", action="store_true", help="with --pending: also the timed-out mutants")
    ap.add_argument("modules", nargs="*")
    args = ap.parse_args()
    if args.generate:
        generate()
    elif args.snapshot:
        snapshot()
    elif args.restore:
        n = restore()
        if n:
            print(f"scripts/mutation: kept {n} verdicts mutmut had reset without re-testing (sources unchanged)")
    elif args.pending:
        chosen = None
        if args.sample_size:
            chosen = sample(args.modules, args.sample_size, args.seed)
            Path(args.sample_file).write_text(json.dumps(chosen))
        print("\n".join(pending(args.modules, chosen, args.retest, args.retest_timeouts)))
    else:
        report(args)


if __name__ == "__main__":
    main()

"""Summarise a mutmut 3 run (``mutants/**/*.meta``) into scripts/bench_results/mutation.md.

Called by scripts/mutation. Score per module = killed / (killed + survived); mutants that were
not reached (timeout), had no covering test, or timed out are counted separately, never as killed.
Surviving mutants are listed with their diff (taken from the mutated module mutmut wrote, the
``__mutmut_orig`` function against the mutant) so each is either killed by a new test or
explained in scripts/mutation_notes.txt.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import json
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# mutmut 3 exit codes of a mutant's test run.
KILLED = {1, 3}
SURVIVED = {0, 5}
NO_TESTS = {33}
TIMEOUT = {36, 24, -24, 152, 255, -9, -15}


def _functions(path: Path) -> dict:
    """Source of every function of a mutated module, by name (class methods included)."""
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    return {node.name: "\n".join(lines[node.lineno - 1:node.end_lineno]) for node in ast.walk(ast.parse(text))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}


def _diff(functions: dict, mutant: str) -> str:
    """Unified diff of mutant ``module.x_name__mutmut_N`` against its original function."""
    name = mutant.rsplit(".", 1)[-1]
    orig = name.rsplit("__mutmut_", 1)[0] + "__mutmut_orig"
    a, b = functions.get(orig), functions.get(name)
    if a is None or b is None:
        return "(source not found)"
    a = a.replace(orig, "f").splitlines()
    b = b.replace(name, "f").splitlines()
    return "\n".join(line for line in difflib.unified_diff(a, b, lineterm="", n=1) if not line.startswith(("---", "+++")))


def pending(modules) -> None:
    """Print the mutants scripts/mutation runs: no verdict yet, surviving, or without tests, of
    ``modules`` (all when empty); a glob for a named module that has no mutants yet."""
    metas = {m.name[: -len(".py.meta")]: m for m in (ROOT / "mutants" / "nearrigid").glob("*.py.meta")}
    for module in modules:
        if module not in metas:
            print(f"nearrigid.{module}.*")
    for module, meta in sorted(metas.items()):
        if modules and module not in modules:
            continue
        for name, code in json.loads(meta.read_text()).get("exit_code_by_key", {}).items():
            if code is None or code in SURVIVED or code in NO_TESTS:
                print(name)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rc", type=int, default=0)
    ap.add_argument("--seconds", type=int, default=0)
    ap.add_argument("--timeout", type=int, default=0)
    ap.add_argument("--pending", action="store_true", help="only list the mutants to run")
    ap.add_argument("modules", nargs="*")
    args = ap.parse_args()
    if args.pending:
        pending(args.modules)
        return
    rows = defaultdict(lambda: defaultdict(int))
    survivors = defaultdict(list)
    for meta in sorted((ROOT / "mutants" / "nearrigid").glob("*.py.meta")):
        module = meta.name[: -len(".py.meta")]
        codes = json.loads(meta.read_text()).get("exit_code_by_key", {})
        for name, code in codes.items():
            kind = ("not run" if code is None else "killed" if code in KILLED else "survived" if code in SURVIVED
                    else "no tests" if code in NO_TESTS else "timeout" if code in TIMEOUT else f"exit {code}")
            rows[module][kind] += 1
            if kind == "survived":
                survivors[module].append(name)
    notes = ROOT / "scripts" / "mutation_notes.txt"
    command = " ".join(["scripts/mutation", "--timeout", str(args.timeout), *args.modules])
    lines = ["# Mutation testing of the core modules of nearrigid/ (mutmut 3, fast tests)", "",
             f"Last command: `{command}`; wall time {args.seconds} s on the shared 2-core machine; mutmut exit "
             f"code {args.rc}" + (" (cut by the timeout: partial)" if args.rc in (124, 130) else "") + ".",
             "Rows of modules the command did not name keep the verdicts of earlier runs.",
             "", "| module | killed | survived | score | not run | no covering test | timeout / other |",
             "|---|---|---|---|---|---|---|"]
    for module, r in sorted(rows.items()):
        k, s = r["killed"], r["survived"]
        other = sum(v for key, v in r.items() if key not in ("killed", "survived", "not run", "no tests"))
        score = f"{100.0 * k / (k + s):.1f}%" if k + s else "-"
        lines.append(f"| {module} | {k} | {s} | {score} | {r['not run']} | {r['no tests']} | {other} |")
    n_table = len(lines)
    lines += ["", "## Surviving mutants", ""]
    for module in sorted(survivors):
        functions = _functions(ROOT / "mutants" / "nearrigid" / f"{module}.py")
        for name in survivors[module]:
            lines += [f"### {name}", "```diff", _diff(functions, name), "```", ""]
    if notes.is_file():
        lines += ["## Notes (tests that kill the first runs' survivors; equivalent mutants, explained)", "",
                  "```", notes.read_text().rstrip(), "```"]
    out = ROOT / "scripts" / "bench_results" / "mutation.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:n_table]))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

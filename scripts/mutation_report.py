"""Summarise a mutmut 3 run (``mutants/**/*.meta``) into scripts/bench_results/mutation.md.

Called by scripts/mutation. Score per module = killed / (killed + survived); mutants that were
not reached (timeout), had no covering test, or timed out are counted separately, never as killed.
Surviving mutants of the core modules are listed with their diff (``mutmut show``) so each is
either killed by a new test or explained in scripts/mutation_notes.txt.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CORE = ("gradients", "dual_graph", "boundary", "features", "clustering", "refine")
# mutmut 3 exit codes of a mutant's test run.
KILLED = {1, 3}
SURVIVED = {0, 5}
NO_TESTS = {33}
TIMEOUT = {36, 24, -24, 152, 255, -9, -15}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rc", type=int, default=0)
    ap.add_argument("--seconds", type=int, default=0)
    ap.add_argument("--timeout", type=int, default=0)
    args = ap.parse_args()
    rows = defaultdict(lambda: defaultdict(int))
    survivors = defaultdict(list)
    for meta in sorted((ROOT / "mutants" / "nearrigid").glob("*.py.meta")):
        module = meta.name[: -len(".py.meta")]
        codes = json.loads(meta.read_text()).get("exit_code_by_key", {})
        for name, code in codes.items():
            kind = ("not run" if code is None else "killed" if code in KILLED else "survived" if code in SURVIVED
                    else "no tests" if code in NO_TESTS else "timeout" if code in TIMEOUT else f"exit {code}")
            rows[module][kind] += 1
            if kind == "survived" and module in CORE:
                survivors[module].append(name)
    notes = ROOT / "scripts" / "mutation_notes.txt"
    lines = ["# Mutation testing of nearrigid/ (mutmut 3, fast tests)", "",
             f"Command: `scripts/mutation --timeout {args.timeout} 'nearrigid.gradients*' 'nearrigid.dual_graph*' 'nearrigid.boundary*' 'nearrigid.features*' 'nearrigid.clustering*'` (the core modules first; the other modules' figures come from an earlier 18-minute pass over all of nearrigid/); wall time {args.seconds} s on the shared 2-core "
             f"machine; mutmut exit code {args.rc}" + (" (cut by the timeout: partial)" if args.rc in (124, 130) else ""),
             "", "| module | killed | survived | score | not run | no covering test | timeout / other |",
             "|---|---|---|---|---|---|---|"]
    for module, r in sorted(rows.items()):
        k, s = r["killed"], r["survived"]
        other = sum(v for key, v in r.items() if key not in ("killed", "survived", "not run", "no tests"))
        score = f"{100.0 * k / (k + s):.1f}%" if k + s else "-"
        lines.append(f"| {module} | {k} | {s} | {score} | {r['not run']} | {r['no tests']} | {other} |")
    lines += ["", "## Surviving mutants of the core modules", ""]
    for module in CORE:
        for name in survivors.get(module, []):
            diff = subprocess.run([sys.executable, "-m", "mutmut", "show", name], cwd=ROOT, capture_output=True, text=True).stdout
            lines += [f"### {name}", "```diff", diff.strip(), "```", ""]
    if notes.is_file():
        lines += ["## Notes (equivalent mutants, explained)", "", notes.read_text()]
    out = ROOT / "scripts" / "bench_results" / "mutation.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:len(rows) + 6]))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

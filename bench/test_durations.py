"""Where the test suite's time goes: per-file totals from a pytest run's JUnit XML.

    .venv/bin/pytest -q -p no:cacheprovider --junitxml=run.xml
    python bench/test_durations.py run.xml [--top 25] [--tests 20] [--markdown]
    python bench/test_durations.py before.xml after.xml   # the two side by side

A test's time is pytest's own (setup, call and teardown together: ``junit_duration_report`` total), so a
package- or session-scoped fixture counts in the first test that uses it. Nothing is run here.
"""

from __future__ import annotations

import argparse
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path


def read(path: Path) -> dict[str, tuple[float, str]]:
    """test id (``file::name``) -> (seconds, outcome) from a JUnit XML file."""
    out: dict[str, tuple[float, str]] = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        cls, name = case.get("classname", ""), case.get("name", "")
        parts = cls.split(".")
        # classname is module path (+ class); the file is the module's path
        mod = [p for p in parts if not p[:1].isupper()]
        klass = [p for p in parts if p[:1].isupper()]
        file = "/".join(mod) + ".py"
        tid = "::".join([file, *klass, name])
        outcome = "passed"
        for tag in ("failure", "error", "skipped"):
            if case.find(tag) is not None:
                outcome = tag
        out[tid] = (float(case.get("time", 0.0)), outcome)
    return out


def per_file(tests: dict[str, tuple[float, str]]) -> dict[str, tuple[float, int]]:
    files: dict[str, list[float]] = defaultdict(list)
    for tid, (secs, _) in tests.items():
        files[tid.split("::")[0]].append(secs)
    return {f: (sum(v), len(v)) for f, v in files.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("xml", nargs="+", type=Path, help="one JUnit XML file, or two (before, after)")
    ap.add_argument("--top", type=int, default=0, help="only the N costliest files (0: all)")
    ap.add_argument("--tests", type=int, default=20, help="also list the N costliest tests")
    ap.add_argument("--markdown", action="store_true", help="a Markdown table")
    args = ap.parse_args()
    runs = [read(p) for p in args.xml]
    files = [per_file(r) for r in runs]
    names = sorted(set().union(*files), key=lambda f: -files[0].get(f, (0.0, 0))[0])
    if args.top:
        names = names[: args.top]
    head = ["file", *[f"{p.stem} s (tests)" for p in args.xml]]
    rows = [[n, *[f"{fl[n][0]:.1f} ({fl[n][1]})" if n in fl else "-" for fl in files]] for n in names]
    totals = ["total", *[f"{sum(s for s, _ in fl.values()):.1f} ({sum(c for _, c in fl.values())})" for fl in files]]
    if args.markdown:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for r in [*rows, totals]:
            print("| " + " | ".join(r) + " |")
    else:
        w = max(len(r[0]) for r in [head, *rows])
        for r in [head, *rows, totals]:
            print(r[0].ljust(w), *[c.rjust(16) for c in r[1:]])
    if args.tests:
        print()
        for i, run in enumerate(runs):
            print(f"the {args.tests} costliest tests of {args.xml[i]}:")
            for tid, (secs, outcome) in sorted(run.items(), key=lambda kv: -kv[1][0])[: args.tests]:
                print(f"  {secs:8.1f} s  {outcome:8s} {tid}")
            not_passed = [(t, o) for t, (_, o) in run.items() if o != "passed"]
            print(f"  not passed: {len(not_passed)}", *[f"\n    {o}: {t}" for t, o in not_passed])


if __name__ == "__main__":
    main()

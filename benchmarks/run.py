"""Run the benchmarks and write benchmarks/RESULTS.md.

    python benchmarks/run.py            # all of them (what `make bench` does)
    python benchmarks/run.py render     # only some; the other sections are kept

Each benchmark is a module ``bench_<name>.py`` with a function ``run() -> str`` that
returns a Markdown section. RESULTS.md keeps one section per benchmark between markers,
so a partial run updates only its own sections.
"""

from __future__ import annotations

import importlib
import platform
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
RESULTS = HERE / "RESULTS.md"
ORDER = ["render", "montecarlo", "measure", "fit", "accuracy", "series", "multiple", "kappa", "fine", "large", "mitsuba_fit", "plan", "tests"]


def _sections(text: str) -> dict[str, str]:
    return {m.group(1): m.group(0) for m in re.finditer(r"<!-- bench:(\w+) -->.*?<!-- /bench:\1 -->", text, re.S)}


def main(names: list[str]) -> int:
    names = names or ORDER
    new, failed = {}, []
    for name in names:
        module = importlib.import_module(f"bench_{name}")
        start = time.time()
        print(f"== {name}", flush=True)
        body = module.run()
        stamp = f"_{time.strftime('%Y-%m-%d')}, {time.time() - start:.0f} s, {platform.processor() or platform.machine()}_"
        new[name] = f"<!-- bench:{name} -->\n{body.strip()}\n\n{stamp}\n<!-- /bench:{name} -->"
        if getattr(module, "failed", False):  # a section that asserts (bench_tests) and failed
            failed.append(name)
    # read only now: another partial run may have written its sections meanwhile
    old = _sections(RESULTS.read_text()) if RESULTS.exists() else {}
    merged = {**old, **new}
    order = ORDER + sorted(k for k in merged if k not in ORDER)
    head = ("# Benchmark results\n\nWritten by `make bench` (`benchmarks/run.py`); each section says what was "
            "measured and against what. Machine: 2 cores, no GPU.\n")
    RESULTS.write_text(head + "\n" + "\n\n".join(merged[k] for k in order if k in merged) + "\n")
    print(f"wrote {RESULTS}")
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    raise SystemExit(main(sys.argv[1:]))

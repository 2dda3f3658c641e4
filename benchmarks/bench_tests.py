"""The tests that `make test` leaves out for time (marked ``bench``), run here.

Long statistical checks whose cost would push the suite past its 15-minute budget on 2
cores: the calibration of the Laplace intervals over 20 noise draws (bench:fit repeats it
over 200) and the pull of a correction map's noise on the fit over 12 draws
(``fit.multiple.map_noise_bias``). They assert as in the suite: a failure here is a
failure of the code, and this section says so.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
failed = False  # set by run(): benchmarks/run.py then exits 1 once RESULTS.md is written


def run() -> str:
    global failed
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "bench", "-p", "no:cacheprovider",
                           "--durations=0", "tests"], cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    durations = [ln for ln in lines if " call " in ln]
    summary = lines[-1] if lines else "(no output)"
    failed = proc.returncode != 0
    verdict = "passed" if not failed else f"FAILED (pytest exit status {proc.returncode})"
    body = "\n".join(f"- `{ln.split()[-1]}`: {ln.split()[0]}" for ln in durations)
    return f"""## Tests left out of `make test` (marked `bench`)

`pytest -m bench`: {verdict}, {seconds:.0f} s: {summary.strip('= ')}.

{body}
"""


if __name__ == "__main__":
    print(run())

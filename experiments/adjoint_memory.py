"""Memory of the gradient in every float leaf of `Params` (the discrete adjoint) against the
forward run: what XLA plans for each compiled program (`memory_analysis`: its temporaries and
outputs) and the process's peak resident set, each program run in a fresh process.

    .venv/bin/python experiments/adjoint_memory.py [--t1 10] [--what forward|grad|both]

The loss is `bench_adjoint.py`'s (mean square feedback torque of a `simulate` at 18 m/s).
"""

import argparse
import json
import os
import resource
import subprocess
import sys

import jax
from _load import sibling

import jaxsbw
from jaxsbw._engine import autodiff


def measure(what: str, t1: float) -> dict:
    """Compile and run one program (`"forward"` or `"grad"`) in this process: XLA's planned
    bytes and this process's peak resident set after the run (MiB)."""
    loss, dyn = sibling("bench_adjoint").loss_of(t1)
    fn = jax.jit(loss if what == "forward" else jax.grad(loss))
    compiled = fn.lower(dyn).compile()
    m = compiled.memory_analysis()
    jax.block_until_ready(compiled(dyn))
    sizes = dict(temp=m.temp_size_in_bytes, output=m.output_size_in_bytes, argument=m.argument_size_in_bytes)
    return _row(what, t1, sizes)


def _row(what, t1, sizes):
    """One row: the planned bytes in MiB, this process's peak resident set, the adjoint's carries."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux
    n = jaxsbw.simulate(jaxsbw.paper_params("dry", V=18.0), t1=t1).t.shape[-1]
    carry_bytes = (18 + 1) * 8 + 2 * 4  # state rows, held voltage, status and step count of one scenario
    return dict(what=what, t1=t1, temp_mib=sizes["temp"] / 2**20, output_mib=sizes["output"] / 2**20,
                argument_mib=sizes["argument"] / 2**20, peak_rss_mib=rss,
                stored_carries_mib=(n - 1) * carry_bytes / 2**20 if what == "grad" else 0.0,
                store_limit_mib=autodiff.ADJOINT_STORE_BYTES / 2**20)


def main(t1=10.0, what=("forward", "grad"), in_process=False):
    """Measure each program of `what` in a fresh process; print and return the rows.
    `in_process` (a test's size): both programs as `bench_adjoint.main` compiles and times them
    in this process, once each (the planned bytes are the same; the peak resident set is this
    process's); each row then holds that run's timings under `"bench_adjoint"`."""
    rows = []
    for w in what if not in_process else ():
        # The child imports what this process imports (the same jaxsbw).
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        out = subprocess.run([sys.executable, __file__, "--t1", str(t1), "--what", w, "--child"], check=True,
                             capture_output=True, text=True, env=env)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    if in_process:
        (timed,) = sibling("bench_adjoint").main(t1=t1, repeats=1, memory=True)["rows"].values()
        rows = [dict(_row(w, t1, timed[f"{w}_bytes"]), bench_adjoint=timed) for w in what]
    print(json.dumps(dict(rows=rows, load_average=os.getloadavg()), indent=1))
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t1", type=float, default=10.0)
    ap.add_argument("--what", default="both", choices=("forward", "grad", "both"))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(measure(a.what, a.t1)))
    else:
        main(a.t1, ("forward", "grad") if a.what == "both" else (a.what,))

"""Where the test run's time goes: compilations, persistent-cache hits and CPU time, per test.

Opt-in, so the default run is unchanged: with `JAXSBW_COMPILE_STATS=DIR` set, tests/conftest.py
registers this plugin and every process (the controller and each xdist worker) writes one JSON
line per test to `DIR/<worker>.jsonl`. Wall-clock times depend on what else runs on the machine;
the counts and the process CPU time do much less, so they are what to compare between runs.

    JAXSBW_COMPILE_STATS=/tmp/cs python -m pytest -q          # the default run, measured
    python tests/compile_stats.py /tmp/cs                      # the table per file, by cost
    python tests/compile_stats.py /tmp/cs --programs           # programs compiled more than once

Per test (its setup, call and teardown, so a module fixture counts where it is first built):
- `cpu`: `time.process_time()` of the worker (every thread), `child_cpu`: that of subprocesses
  it waited for (the CLI tests), `wall`: elapsed seconds;
- `trace`/`lower`: seconds JAX spent tracing to a jaxpr and lowering to MLIR (events
  `/jax/core/compile/jaxpr_trace_duration`, `.../jaxpr_to_mlir_module_duration`);
- `compiles`: XLA backend compilations (`/jax/core/compile/backend_compile_duration`), split into
  persistent-cache `hits` (loaded, not compiled) and misses, with their seconds; each with its
  program name and cache key, so the same program compiled in two files shows up.
"""

import json
import os
import resource
import sys
import time
from collections import defaultdict

import pytest

TRACE = "/jax/core/compile/jaxpr_trace_duration"
LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
BACKEND = "/jax/core/compile/backend_compile_duration"
HIT = "/jax/compilation_cache/cache_hits"


def _child_cpu():
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


class CompileStats:
    """The pytest plugin; one instance per process."""

    def __init__(self, directory):
        self.directory = directory
        self.current = None
        self.outside = self._blank("(outside tests)")
        self.key = None
        self.hit = False
        self.file = None
        self.start = (time.process_time(), time.perf_counter(), _child_cpu())
        self.seen = set()
        self._listen()
        self._wrap_entry_points()

    @staticmethod
    def _blank(nodeid):
        return dict(nodeid=nodeid, cpu=0.0, child_cpu=0.0, wall=0.0, trace=0.0, trace_n=0, trace_cpu=0.0,
                    lower=0.0, lower_n=0, lower_cpu=0.0, programs=[])

    def _record(self):
        return self.current if self.current is not None else self.outside

    def _listen(self):
        import jax._src.compiler as compiler
        from jax import monitoring

        # The process CPU time at the start of each (possibly nested) event: a jit traced inside
        # another's tracing is counted once, in the outermost.
        started = {TRACE: [], LOWER: [], BACKEND: []}

        def on_start(event, value, **kwargs):
            if event in started:
                started[event].append(time.process_time())

        def on_duration(event, seconds, **kwargs):
            if event not in started or not started[event]:
                return
            cpu = time.process_time() - started[event].pop()
            outermost = not started[event]
            record = self._record()
            if event == BACKEND:
                record["programs"].append(dict(name=kwargs.get("fun_name", "?"), seconds=seconds, cpu=cpu,
                                               hit=self.hit, key=self.key))
                self.hit, self.key = False, None
            elif outermost:
                kind = "trace" if event == TRACE else "lower"
                record[kind] += seconds
                record[kind + "_cpu"] += cpu
                record[kind + "_n"] += 1

        def on_event(event, **kwargs):
            if event == HIT:
                self.hit = True

        monitoring.register_scalar_listener(on_start)
        monitoring.register_event_duration_secs_listener(on_duration)
        monitoring.register_event_listener(on_event)

        # The cache key names a program independently of the process that compiled it.
        hit_log, miss_log = compiler.log_persistent_cache_hit, compiler.log_persistent_cache_miss

        def log_hit(module_name, cache_key):
            self.key = cache_key
            hit_log(module_name, cache_key)

        def log_miss(module_name, cache_key):
            self.key = cache_key
            miss_log(module_name, cache_key)

        compiler.log_persistent_cache_hit, compiler.log_persistent_cache_miss = log_hit, log_miss

    def _wrap_entry_points(self):
        """Name the static set-up of each new call of the engine's two compiled entry points
        (what makes them compile again): `first` lists them in the test that first called them."""
        import equinox as eqx
        import jax

        import jaxsbw._simulation.simulate as simulate
        import jaxsbw._simulation.sweep as sweep

        def describe(args):
            dynamic, static = eqx.partition(args, eqx.is_array)
            shapes = [f"{x.dtype}{list(x.shape)}" for x in jax.tree.leaves(dynamic)]
            # The treedef of the static part names Params' static fields, n, dt, the integrator.
            tree = str(jax.tree.structure(static)).replace("None, ", "").replace("*, ", "")
            values = [x for x in jax.tree.leaves(static) if not callable(x)]
            return f"{tree} {values} {sorted(set(shapes))}"

        stats = self

        class Wrapper:
            """Records the call, then calls the compiled function; anything else (`.lower`,
            which experiments/engine_kernels.py uses) is the compiled function's."""

            def __init__(self, name, original):
                self.name, self.original = name, original

            def __call__(self, *args, **kwargs):
                signature = f"{self.name} {describe((args, kwargs))}"
                if signature not in stats.seen:
                    stats.seen.add(signature)
                    stats._record().setdefault("first", []).append(signature)
                return self.original(*args, **kwargs)

            def __getattr__(self, attribute):
                return getattr(self.original, attribute)

        def wrap(module, name):
            setattr(module, name, Wrapper(name, getattr(module, name)))

        wrap(simulate, "_simulate_batch")
        wrap(sweep, "_run_chunk")

    def _write(self, record):
        if self.file is None:
            os.makedirs(self.directory, exist_ok=True)
            worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
            self.file = open(os.path.join(self.directory, f"{worker}-{os.getpid()}.jsonl"), "a")
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.current = record = self._blank(item.nodeid)
        cpu, wall, child = time.process_time(), time.perf_counter(), _child_cpu()
        yield
        record["cpu"] = time.process_time() - cpu
        record["wall"] = time.perf_counter() - wall
        record["child_cpu"] = _child_cpu() - child
        self.current = None
        self._write(record)
        # What is not in a test (imports, collection) is the process total less the tests.
        for name in ("cpu", "wall", "child_cpu"):
            self.outside[name] -= record[name]

    def pytest_runtest_logreport(self, report):
        if self.current is not None and report.failed:
            self.current["failed"] = True

    def pytest_unconfigure(self, config):
        cpu, wall, child = self.start
        self.outside["cpu"] += time.process_time() - cpu
        self.outside["wall"] += time.perf_counter() - wall
        self.outside["child_cpu"] += _child_cpu() - child
        self._write(self.outside)
        self.file.close()


def _load(directory):
    records = []
    for name in sorted(os.listdir(directory)):
        if name.endswith(".jsonl"):
            worker = name.split("-")[0]
            with open(os.path.join(directory, name)) as f:
                for line in f:
                    record = json.loads(line)
                    record["worker"] = worker
                    records.append(record)
    return records


def _table(records):
    files = defaultdict(lambda: defaultdict(float))
    for r in records:
        name = r["nodeid"].split("::")[0]
        if name == "(outside tests)":
            name = f"(outside tests, {r['worker']})"
        f = files[name]
        f["tests"] += name.startswith("tests/")
        for k in ("cpu", "child_cpu", "wall", "trace", "lower", "trace_n"):
            f[k] += r.get(k + "_cpu", r[k]) if k in ("trace", "lower") else r[k]
        for p in r["programs"]:
            f["hits" if p["hit"] else "misses"] += 1
            f["hit_s" if p["hit"] else "miss_s"] += p.get("cpu", p["seconds"])
    rows = sorted(files.items(), key=lambda kv: -(kv[1]["cpu"] + kv[1]["child_cpu"]))
    header = ("file", "tests", "cpu s", "child cpu s", "wall s", "compiles", "compile cpu s", "hits",
              "hit cpu s", "traces", "trace cpu s", "lower cpu s")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    total = defaultdict(float)
    for name, f in rows:
        for k, v in f.items():
            total[k] += v
        lines.append(_row(name, f))
    lines.append(_row("**total**", total))
    return "\n".join(lines)


def _row(name, f):
    return (f"| {name} | {int(f['tests'])} | {f['cpu']:.1f} | {f['child_cpu']:.1f} | {f['wall']:.1f} | "
            f"{int(f['misses'])} | {f['miss_s']:.1f} | {int(f['hits'])} | {f['hit_s']:.1f} | "
            f"{int(f['trace_n'])} | {f['trace']:.1f} | {f['lower']:.1f} |")


def _programs(records):
    """Programs (by cache key) compiled, not loaded, more than once in the run."""
    by_key = defaultdict(list)
    for r in records:
        for p in r["programs"]:
            if p["key"] is not None:
                by_key[p["key"]].append((r["nodeid"], r["worker"], p))
    lines = []
    for key, uses in sorted(by_key.items(), key=lambda kv: -sum(p["seconds"] for *_, p in kv[1])):
        misses = [u for u in uses if not u[2]["hit"]]
        if len(uses) > 1:
            seconds = sum(u[2].get("cpu", u[2]["seconds"]) for u in misses)
            lines.append(f"{uses[0][2]['name']}: {len(misses)} compiles ({seconds:.1f} s), "
                         f"{len(uses) - len(misses)} hits; key {key[:40]}")
            for nodeid, worker, p in uses:
                lines.append(f"    {'hit ' if p['hit'] else 'MISS'} {p.get('cpu', p['seconds']):6.2f} s {worker} {nodeid}")
    return "\n".join(lines)


if __name__ == "__main__":
    records = _load(sys.argv[1])
    print(_programs(records) if "--programs" in sys.argv else _table(records))

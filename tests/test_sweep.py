"""Parameter sweeps: metrics equal per-scenario `jaxsbw.simulate`, failures stay local,
files round-trip, gradients match finite differences, sharding and threads equal one device."""

import json
import os
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsbw
from jaxsbw._cli import main

# One output grid and chunk for the default metrics: the sweeps below that need no other
# shape run the `mixed` fixture's compiled program (t1=T1, chunks of CHUNK scenarios).
T1 = 1.0
CHUNK = 4


def metrics_of(traj):
    """The sweep's default metrics, computed here from a `simulate` trajectory."""
    tracking = np.asarray(traj.delta_ref - traj.delta_fw)
    fb = np.asarray(traj.feedback_torque)
    return dict(
        peak_feedback_torque=np.max(np.abs(fb)),
        rms_feedback_torque=np.sqrt(np.mean(fb**2)),
        peak_tau_e=np.max(np.abs(traj.tau_e)),
        peak_x2=np.max(np.abs(traj.x2)),
        tracking_rms_error=np.sqrt(np.mean(tracking**2)),
        peak_motor_voltage=np.max(np.abs(traj.motor_voltage)),
        peak_motor_current_incl_start=np.max(np.abs(traj.motor_current)),
        # After the start transient: the samples from t = 0.1 s on (docs/sweeps.md).
        peak_motor_current=np.max(np.abs(np.asarray(traj.motor_current)[np.asarray(traj.t) >= 0.1 - 1e-12])),
        peak_handwheel_torque=np.max(np.abs(traj.handwheel_torque)),
        peak_torsion_bar_torque=np.max(np.abs(traj.torsion_bar_torque)),
    )


# Rows: two scenarios below the voltage limit, one whose voltage reaches it, and one with a
# 5-m road that leaves the physical bounds (|x2| > 1 m): diverged.
ROWS = dict(V=[10.0, 25.0, 10.0, 10.0], steer_amp=[0.52, 0.3, 1.2, 0.52], w_amp=[0.009, 0.005, 0.009, 5.0])


@pytest.fixture(scope="module")
def mixed():
    base = jaxsbw.paper_params("wet")
    result = jaxsbw.sweep(base, samples=ROWS, t1=T1, chunk_size=CHUNK, progress=False)
    return base, result


def test_metrics_equal_simulate_per_scenario(mixed):
    base, result = mixed
    assert result.n == 4
    np.testing.assert_array_equal(result.ok, [True, True, True, False])
    for i in range(3):
        traj = jaxsbw.simulate(base.replace(**{k: v[i] for k, v in ROWS.items()}), t1=T1)
        # The same engine, reduced in its time loop here and from the stored samples there.
        for name, value in metrics_of(traj).items():
            np.testing.assert_allclose(result.metrics[name][i], value, rtol=1e-10, err_msg=f"row {i} {name}")
    assert float(result.metrics["peak_motor_voltage"][2]) == pytest.approx(base.v_max)


def _loop_kernels(hlo_text: str, state_shape: str) -> tuple[list[str], list[str]]:
    """The kernels (fusions, copies, concatenations, conditionals, calls) of the `while` body
    of optimised HLO text that updates the state (an output of `state_shape`), and every
    instruction they run (the body's and those of the computations it calls)."""
    bodies, current = {}, None
    for line in hlo_text.splitlines():
        m = re.match(r"^(?:ENTRY )?(%[\w.\-]+) .*\{\s*$", line)
        if m:
            current = m.group(1)
            bodies[current] = []
        elif line.startswith("}"):
            current = None
        elif current:
            bodies[current].append(line)
    for line in hlo_text.splitlines():
        if " while(" in line:
            body = bodies[re.search(r"body=(%[\w.\-]+)", line).group(1)]
            kernels = [x for x in body
                       if re.search(r"= \S+ (fusion|copy|concatenate|conditional|custom-call|dot|call|while)\(", x)]
            if any(f" = {state_shape}" in x for x in kernels):
                seen, todo, instructions = set(), list(body), []
                while todo:
                    x = todo.pop()
                    instructions.append(x)
                    called = re.findall(r"(?:calls|body|condition|to_apply)=(%[\w.\-]+)", x)
                    for group in re.findall(r"branch_computations=\{([^}]*)\}", x):
                        called += re.findall(r"%[\w.\-]+", group)
                    for name in called:
                        if name not in seen:
                            seen.add(name)
                            todo.extend(bodies.get(name, []))
                return kernels, instructions
    raise AssertionError("no while body updates the state")


def test_a_step_of_the_sweeps_loop_runs_few_kernels(mixed):
    """A guard on the engine's speed: each kernel a step is a dispatch to XLA's thread pool
    (docs/engine.md, "Where the engine's time goes"). With the 12
    default metrics a step was 28 kernels (a kernel per metric: XLA fuses no concatenation of
    more than 8 arrays) and the fade-in window's trigonometry, then 17; the products by
    reciprocals in the controller and the barrier before the next voltage make it 13."""
    from jaxsbw._engine.metrics import metric_specs
    from jaxsbw._engine.sampling import Traces
    from jaxsbw._simulation import sweep as _sweep
    from jaxsbw._simulation.scenarios import batched_params

    base, _ = mixed
    params = jax.tree.map(np.asarray, batched_params(base, ROWS, CHUNK))
    options = _sweep.SweepOptions(n=1001, decimation=1, specs=metric_specs(None), keep=False,
                                  integrator=jaxsbw.Exponential(), fade_in=False)  # as the `mixed` sweep's
    compiled = _sweep._run_chunk.lower((params, Traces()), jaxsbw.Eq48RoadFeel(), options,
                                       _sweep.mesh_of(None)).compile()
    kernels, instructions = _loop_kernels(compiled.compiled.as_text(), f"f64[18,{CHUNK}]")
    assert len(kernels) <= 8, "\n".join(kernels)
    assert any(re.search(r" multiply\(", x) for x in instructions)  # the fused computations were read
    assert not any(re.search(r" (sine|cosine)\(", x) for x in instructions)  # no fade-in: no trigonometry


@pytest.mark.slow  # two brush-tire programs; tests/test_traces.py compares kept trajectories with simulate by default
def test_kept_trajectories_equal_simulate():
    base = jaxsbw.paper_params("dry", tire="brush")
    rows = dict(V=[12.0, 30.0])
    r = jaxsbw.sweep(base, samples=rows, t1=0.5, keep_trajectories=True, progress=False, metrics=["peak_tau_e"])
    for i, V in enumerate(rows["V"]):
        traj = jaxsbw.simulate(base.replace(V=V), t1=0.5)
        for name in ("delta_fw", "tau_e", "x2", "feedback_torque", "motor_voltage"):
            np.testing.assert_allclose(r.trajectories[name][i], getattr(traj, name), rtol=1e-12, atol=1e-12,
                                       err_msg=name)
        np.testing.assert_allclose(r.trajectories["tracking_error"][i], traj.delta_ref - traj.delta_fw, atol=1e-15)
        np.testing.assert_allclose(r.metrics["peak_tau_e"][i], np.max(np.abs(traj.tau_e)), rtol=1e-12)


def test_failure_stays_local(mixed):
    _, result = mixed
    assert "diverged" in result.reasons[3] and result.reasons[0] == "ok"
    assert list(result.failures()) == [3]
    for name, values in result.metrics.items():
        assert np.isnan(values[3]), name  # never a number for a failed row
        assert np.all(np.isfinite(values[:3])), name


@pytest.mark.slow  # the adaptive sweep program; the engine against the adaptive reference is in tests/test_engine.py
def test_adaptive_integrator_gives_the_same_metrics_and_failures():
    base = jaxsbw.paper_params("dry")
    rows = dict(w_amp=[0.009, 5.0, 0.003], V=[10.0, 10.0, 30.0])
    kw = dict(samples=rows, t1=0.3, chunk_size=3, progress=False, metrics=["peak_x2", "rms_feedback_torque"])
    exact = jaxsbw.sweep(base, **kw)
    adaptive = jaxsbw.sweep(base, integrator=jaxsbw.Adaptive(rtol=1e-10, atol=1e-12), **kw)
    for r in (exact, adaptive):
        np.testing.assert_array_equal(r.ok, [True, False, True])
        assert "diverged" in r.reasons[1]
    for name in exact.metrics:
        np.testing.assert_allclose(adaptive.metrics[name][[0, 2]], exact.metrics[name][[0, 2]], rtol=1e-7)


def test_step_limit_is_reported_per_row():
    r = jaxsbw.sweep(jaxsbw.paper_params("dry"), grid={"V": [10.0, 20.0]}, t1=0.02, integrator=jaxsbw.Adaptive(max_steps=1),
                     progress=False, metrics=["peak_x2"])
    assert not r.ok.any() and all("max_steps" in m for m in r.reasons)
    assert np.all(np.isnan(r.metrics["peak_x2"]))


def test_grid_order_chunking_and_padding():
    base = jaxsbw.paper_params("dry")
    grid = {"V": [8.0, 16.0, 24.0], "k2": [4000.0, 12000.0]}
    # chunk_size 4 (two chunks, the second padded) against one chunk of 6; every default metric.
    a = jaxsbw.sweep(base, grid=grid, t1=T1, chunk_size=CHUNK, progress=False)
    b = jaxsbw.sweep(base, samples=a.params, t1=T1, chunk_size=6, progress=False)
    np.testing.assert_array_equal(a.params["V"], [8, 8, 16, 16, 24, 24])
    np.testing.assert_array_equal(a.params["k2"], [4000, 12000] * 3)
    for name in a.metrics:
        np.testing.assert_allclose(a.metrics[name], b.metrics[name], rtol=1e-13)
    # Each metric depends on its own row only: k2 changes x2, not the bicycle's tau_e.
    x2 = np.asarray(a.metrics["peak_x2"]).reshape(3, 2)
    tau = np.asarray(a.metrics["peak_tau_e"]).reshape(3, 2)
    assert np.all(x2[:, 0] != x2[:, 1]) and np.allclose(tau[:, 0], tau[:, 1], rtol=1e-12)


@pytest.mark.slow  # one more sweep program; every reduction is checked by test_every_reduction_propagates_nan...
def test_custom_metrics_and_odd_grid_length():
    # n - 1 = 277 output intervals: not a multiple of the gradient checkpoints' segment.
    base = jaxsbw.paper_params("icy")
    specs = {"final_x2": ("x2", "final"), "mean_delta_fw": ("delta_fw", "mean"), "min_tau": ("tau_e", "min")}
    r = jaxsbw.sweep(base, grid={"V": [12.0]}, t1=0.277, metrics=specs, progress=False)
    traj = jaxsbw.simulate(base.replace(V=12.0), t1=0.277)
    np.testing.assert_allclose(r.metrics["final_x2"][0], traj.x2[-1], rtol=1e-10)
    np.testing.assert_allclose(r.metrics["mean_delta_fw"][0], np.mean(traj.delta_fw), rtol=1e-10)
    np.testing.assert_allclose(r.metrics["min_tau"][0], np.min(traj.tau_e), rtol=1e-10)


def test_save_npz_and_csv(mixed, tmp_path):
    _, result = mixed
    files = result.save(tmp_path)
    data = np.load(files["npz"])
    np.testing.assert_array_equal(data["param_V"], ROWS["V"])
    np.testing.assert_array_equal(data["ok"], result.ok)
    assert "diverged" in str(data["reasons"][3])
    np.testing.assert_allclose(data["metric_peak_x2"], result.metrics["peak_x2"])
    lines = files["csv"].read_text().splitlines()
    header = [line for line in lines if not line.startswith("#")][0].split(",")
    assert header[:3] == ["V [m/s]", "steer_amp [rad]", "w_amp [m]"] and "peak_tau_e [N m]" in header
    table = np.loadtxt(files["csv"], delimiter=",", skiprows=lines.index(",".join(header)) + 1)
    np.testing.assert_allclose(table[:, header.index("tracking_rms_error [rad]")],
                               result.metrics["tracking_rms_error"], rtol=1e-9)
    assert not list(tmp_path.glob(".*.tmp"))
    # Provenance: the package version and every parameter that was not swept.
    assert lines[0].startswith("# jaxsbw ")
    others = next(line for line in lines if line.startswith("# other parameters:"))
    assert " k2=" in others and " V=" not in others and "tire=linear" in others
    # One set with its manifest; the directory is the set's, so a user's file there is refused.
    from jaxsbw._files import verify_output_dir

    assert set(verify_output_dir(tmp_path)["files"]) == {"sweep.npz", "sweep.csv"}
    (tmp_path / "mine.txt").write_text("")
    with pytest.raises(ValueError, match=r"directory .* holds mine.txt, which no jaxsbw run wrote"):
        result.save(tmp_path)
    assert (tmp_path / "mine.txt").exists() and files["npz"].exists()
    with pytest.raises(ValueError, match=r"name='../x' is not allowed"):
        result.save(tmp_path / "other", name="../x")


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(grid={"mass": [1.0]}), "unknown or non-numeric parameter 'mass'"),
        (dict(grid={"steer_input": [1.0]}), "non-numeric parameter 'steer_input'"),
        (dict(grid={"V": [10.0, -1.0]}), r"parameter V=.*-1.0.* \(at batch index \[1\]\) is not allowed"),
        (dict(grid={"V": [1.0]}, samples={"V": [1.0]}), "not both"),
        (dict(samples={"V": [1.0, 2.0], "k2": [5000.0]}), "same length"),
        (dict(grid={"V": []}), "non-empty"),
        (dict(grid={"V": [10.0]}, metrics=["peak_speed"]), "unknown metric"),
        (dict(grid={"V": [10.0]}, metrics={"m": ("x2", "median")}), "unknown reduction"),
        (dict(grid={"V": [10.0]}, integrator="rk4"), "integrator='rk4'"),
        (dict(grid={"V": [10.0]}, chunk_size=0), "chunk_size=0"),
        (dict(grid={"V": [10.0]}, workers=0), "workers=0"),
        (dict(grid={"V": [10.0]}, t1=-1.0), "t1=-1.0"),
        (dict(grid={"V": [10.0]}, dt=0.0025), r"dt=0.0025 is not allowed with ctrl_period=0.001"),
        (dict(grid={"ctrl_period": [1e-3, 2e-3]}, dt=0.003, t1=0.9), r"dt=0.003 is not allowed with ctrl_period=0.002"),
        (dict(grid={"ctrl_period": [1e-3, 2e-3]}, keep_trajectories=True), "needs one output grid"),
        (dict(grid={"ctrl_period": [1e-3, -2e-3]}), "ctrl_period"),
        (dict(grid={"ctrl_period": [1e-3]}, steering=np.zeros(1001)), "ctrl_period cannot be swept with steering"),
    ],
)
def test_bad_arguments_raise_before_any_work(kwargs, pattern):
    kwargs = {"t1": 1.0, **kwargs}
    with pytest.raises(ValueError, match=pattern):
        jaxsbw.sweep(jaxsbw.paper_params("dry"), **kwargs)


@pytest.mark.slow  # the heaviest sweep test; tests/test_traces.py differentiates a sweep in the default run
def test_grad_of_a_sweep_metric_matches_finite_differences():
    base = jaxsbw.paper_params("dry")

    def loss(V, k2):
        r = jaxsbw.sweep(base.replace(k2=k2), samples={"V": V}, t1=0.2, chunk_size=2,
                         progress=False, metrics=["rms_feedback_torque", "peak_x2"])
        return jnp.sum(r.metrics["rms_feedback_torque"]) + 1e3 * jnp.sum(r.metrics["peak_x2"])

    V, k2 = jnp.array([8.0, 34.0]), jnp.asarray(9000.0)  # the second reaches the voltage limit
    gV, gk2 = jax.grad(loss, argnums=(0, 1))(V, k2)
    fV, fk2 = jax.jacfwd(loss, argnums=(0, 1))(V, k2)
    np.testing.assert_allclose(fV, gV, rtol=1e-10)
    np.testing.assert_allclose(fk2, gk2, rtol=1e-10)
    h = 1e-4
    for i in range(2):
        fd = (loss(V.at[i].add(h), k2) - loss(V.at[i].add(-h), k2)) / (2 * h)
        np.testing.assert_allclose(gV[i], fd, rtol=1e-6)
    fd_k2 = (loss(V, k2 + 1.0) - loss(V, k2 - 1.0)) / 2.0
    np.testing.assert_allclose(gk2, fd_k2, rtol=1e-5)
    assert abs(float(gk2)) > 0


SHARDED = textwrap.dedent(
    """
    import json, sys
    import numpy as np, jax
    import jaxsbw
    assert len(jax.devices()) == 4, jax.devices()
    base = jaxsbw.paper_params("dry")
    rows = dict(V=np.linspace(6.0, 22.0, 7), steer_amp=[0.5, 0.5, 0.5, 1.2, 0.5, 0.5, 0.5])
    out = {}
    for integrator in sys.argv[1:]:
        kw = dict(samples=rows, t1=0.4, chunk_size=6, integrator=integrator, progress=False,
                  metrics=["peak_tau_e", "rms_feedback_torque", "tracking_rms_error"])
        many = jaxsbw.sweep(base, **kw)
        one = jaxsbw.sweep(base, devices=jax.devices()[:1], workers=1, **kw)
        out[integrator] = dict(
            status=[np.asarray(many.status).tolist(), np.asarray(one.status).tolist()],
            diff={k: float(np.max(np.abs(np.asarray(many.metrics[k]) / np.asarray(one.metrics[k]) - 1)))
                  for k in many.metrics},
        )
    print("RESULT" + json.dumps(out))
    """
)


def _run_sharded(integrators):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", SHARDED, *integrators], env=env, capture_output=True, text=True,
                          timeout=250)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT", 1)[1])
    for integrator, r in out.items():
        assert r["status"][0] == r["status"][1] == [0] * 7, integrator
        # Each scenario's arithmetic does not depend on its neighbours: equal to rounding.
        for k, d in r["diff"].items():
            assert d < 1e-10, (integrator, k, d)
    return out


@pytest.mark.slow  # a subprocess with four devices; test_threads_equal_one_worker stays in the default run
def test_sharded_over_four_cpu_devices_equals_one_device():
    _run_sharded(["exponential"])


@pytest.mark.slow
def test_sharded_adaptive_equals_one_device():
    _run_sharded(["adaptive"])


def test_threads_equal_one_worker():
    base = jaxsbw.paper_params("dry")
    kw = dict(grid={"V": np.linspace(6.0, 34.0, 9)}, t1=T1, chunk_size=CHUNK, progress=False)  # 3 chunks
    a = jaxsbw.sweep(base, workers=1, **kw)
    b = jaxsbw.sweep(base, workers=3, **kw)
    for name in a.metrics:
        np.testing.assert_array_equal(a.metrics[name], b.metrics[name])


MULTI_PROCESS = textwrap.dedent(
    """
    import json, sys
    import numpy as np, jax
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=sys.argv[1], num_processes=2, process_id=int(sys.argv[2]))
    import jaxsbw
    assert len(jax.devices()) == 4 and len(jax.local_devices()) == 2, jax.devices()
    base = jaxsbw.paper_params("dry")
    rows = dict(V=np.linspace(6.0, 22.0, 7), steer_amp=[0.5, 0.5, 0.5, 1.2, 0.5, 0.5, 0.5])
    kw = dict(samples=rows, t1=0.4, chunk_size=4, progress=False,
              metrics=["peak_tau_e", "rms_feedback_torque", "tracking_rms_error"])
    every = jaxsbw.sweep(base, **kw)  # default: jax.devices(), a mesh over both processes
    alone = jaxsbw.sweep(base, devices=jax.local_devices()[:1], **kw)
    print("RESULT" + json.dumps(dict(
        status=np.asarray(every.status).tolist(),
        diff={k: float(np.max(np.abs(np.asarray(every.metrics[k]) / np.asarray(alone.metrics[k]) - 1)))
              for k in every.metrics})))
    """
)


@pytest.mark.slow
def test_sweep_over_a_mesh_spanning_two_processes_equals_one_device():
    # jax.distributed on one machine: two processes with two CPU devices each, one global mesh.
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        address = f"localhost:{s.getsockname()[1]}"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen([sys.executable, "-c", MULTI_PROCESS, address, str(i)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=250) for p in procs]  # inside the 300-s limit of every test
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    results = [json.loads(out.split("RESULT", 1)[1]) for out, _ in outs]
    assert results[0] == results[1]  # every process gets the whole result
    assert results[0]["status"] == [0] * 7
    for k, d in results[0]["diff"].items():
        assert d < 1e-10, (k, d)


def test_cli_sweep_writes_metrics_and_heatmaps(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--param", "V=5:30:3", "--param", "k2=3000,15000", "--t1", str(T1), "--chunk-size", str(CHUNK),
            "--out", str(out), "--cache-dir", "none"]
    assert main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert "sweep.csv" in names and "sweep.npz" in names
    assert "heatmap_peak_feedback_torque.png" in names and "heatmap_tracking_rms_error.png" in names
    from jaxsbw._files import MANIFEST_NAME, verify_output_dir

    assert set(verify_output_dir(out)["files"]) == set(names) - {MANIFEST_NAME}
    data = np.load(out / "sweep.npz")
    np.testing.assert_allclose(data["param_V"], [5, 5, 17.5, 17.5, 30, 30])
    assert data["ok"].all()
    assert "6/6 scenarios ok" in capsys.readouterr().out


def test_heatmap_cells_are_equal_and_ticks_are_the_swept_values():
    import matplotlib.pyplot as plt

    from jaxsbw._report.plots import MAX_TICK_LABELS, heatmap_figure

    rows = np.array([5.0, 17.5, 30.0])
    columns = np.array([2000.0, 4000.0, 6000.0, 8000.0, 10000.0, 15000.0, 30000.0])  # unevenly spaced
    data = np.arange(21.0).reshape(3, 7)
    data[1, 2] = np.nan
    fig = heatmap_figure(data, rows, columns, row_label="V [m/s]", column_label="k2 [N/m]", value_label="x")
    ax = fig.axes[0]
    # Tick i sits at the centre of cell i and names the value swept there.
    assert [t.get_text() for t in ax.get_xticklabels()] == ["2000", "4000", "6000", "8000", "10000", "15000", "30000"]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["5", "17.5", "30"]
    np.testing.assert_array_equal(ax.get_xticks(), np.arange(7))
    np.testing.assert_array_equal(ax.get_yticks(), np.arange(3))
    # One unit-wide cell per grid point, rows upwards: cell (i, j) holds data[i, j].
    (image,) = ax.get_images()
    assert tuple(image.get_extent()) == (-0.5, 6.5, -0.5, 2.5) and image.origin == "lower"
    shown = image.get_array()
    assert shown.mask[1, 2] and np.array_equal(shown.filled(-1.0)[~shown.mask], data[~np.isnan(data)])
    plt.close(fig)

    many = np.geomspace(1e3, 1e5, 30)
    fig = heatmap_figure(np.ones((2, 30)), [1.0, 2.0], many, row_label="a", column_label="b", value_label="c")
    ax = fig.axes[0]
    positions = ax.get_xticks().astype(int)
    assert 1 < len(positions) <= MAX_TICK_LABELS and positions[0] == 0
    assert [t.get_text() for t in ax.get_xticklabels()] == [f"{many[i]:g}" for i in positions]
    plt.close(fig)


@pytest.mark.parametrize(
    "args, pattern",
    [
        (["--param", "mass=1:2:3"], "unknown or non-numeric parameter 'mass'"),
        (["--param", "V=-5:30:3"], "parameter V=.* is not allowed"),
        (["--param", "V=5:30"], "START:STOP:COUNT"),
        (["--param", "V=fast"], "values must be numbers"),
        (["--param", "V=5,10", "--set", "V=3"], "both swept"),
        (["--param", "V=5,10", "--t1", "0"], "t1=0.0 is not allowed"),
        (["--param", "V=5,10", "--steering-torque", "torque.csv"], "steering_torque is not allowed with driver='angle'"),
        (["--param", "V=5,10", "--set", "handwheel=actuator", "--set", "driver=torque", "--steering-torque",
          "no_such_torque.csv"], "no_such_torque.csv"),
    ],
)
def test_cli_bad_input_one_line_and_nothing_written(args, pattern, tmp_path, capsys):
    import re

    out = tmp_path / "never"
    assert main(["sweep", *args, "--out", str(out), "--cache-dir", "none"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(pattern, err), err
    assert not out.exists()


def test_bench_sweep_experiment_at_this_file_s_size(tmp_path):
    # experiments/bench_sweep.py (docs/engine.md's sweep table) on 4 sine and 2 brush scenarios
    # over this file's T1 in chunks of CHUNK (its sine sweep is this file's program), one scipy
    # run each, the adaptive references over the whole second (the brush step comes at 0.5 s).
    from helpers import load_experiment

    bench = load_experiment("bench_sweep")
    r = bench.main(smoke=True, out=tmp_path, n=4, brush_n=2, t1=T1, chunk_size=CHUNK, repeats=1, scipy_n=1,
                   t1_reference=T1)
    assert (tmp_path / "bench_sweep.md").is_file() and (tmp_path / "bench_sweep.json").is_file()
    assert r["sweep"]["ok"] == r["sweep"]["n"] == 4
    # The NumPy peer runs the same discretisation: equal to rounding. The adaptive reference
    # integrates the same sampled-data loop.
    assert r["numpy"]["max_rel_diff_to_jaxsbw"] < 1e-9
    assert max(r["accuracy"]["sine"].values()) < 1e-8 and max(r["accuracy"]["brush"].values()) < 1e-6
    assert r["ratios"]["scipy_over_jaxsbw"] > 1


@pytest.mark.slow  # one more sweep program; tests/test_traces.py compares a sweep with simulate by default
def test_step_input_matches_simulate():
    base = jaxsbw.paper_params("dry", steer_input="step")
    r = jaxsbw.sweep(base, samples={"steer_t0": [0.1, 0.25]}, t1=0.5, progress=False)
    assert r.ok.all()
    for i, t0 in enumerate([0.1, 0.25]):
        expected = metrics_of(jaxsbw.simulate(base.replace(steer_t0=t0), t1=0.5))
        for name in ("peak_tau_e", "rms_feedback_torque", "tracking_rms_error"):
            np.testing.assert_allclose(r.metrics[name][i], expected[name], rtol=1e-10, err_msg=name)


@pytest.mark.slow  # one more sweep program; the metrics against simulate stay in the default run
def test_road_feel_callable_equals_eq48():
    base = jaxsbw.paper_params("wet")

    def eq48(x):  # the same law, as a callable network would be evaluated
        return base.a * x[0] + base.b * x[1] + base.c * x[2]

    kw = dict(grid={"V": [9.0, 14.0]}, t1=0.4, progress=False, metrics=["rms_feedback_torque"])
    a = jaxsbw.sweep(base, **kw)
    b = jaxsbw.sweep(base, road_feel=eq48, **kw)
    np.testing.assert_allclose(b.metrics["rms_feedback_torque"], a.metrics["rms_feedback_torque"], rtol=1e-10)


def test_same_sweep_twice_is_bit_identical():
    base = jaxsbw.paper_params("dry", v_max=60.0)  # some rows reach the voltage limit
    grid = {"V": [8.0, 16.0, 24.0], "steer_amp": [0.2, 0.6]}
    a = jaxsbw.sweep(base, grid=grid, t1=T1, chunk_size=CHUNK, progress=False)
    b = jaxsbw.sweep(base, grid=grid, t1=T1, chunk_size=CHUNK, progress=False)
    for name in a.metrics:
        np.testing.assert_array_equal(a.metrics[name], b.metrics[name])
    np.testing.assert_array_equal(a.status, b.status)


def test_block_start_path_equals_the_engine(monkeypatch):
    """Large sweeps of the sine input take the block-start path; the rows whose voltage
    reaches the limit go back to the engine, a diverged row stays diverged."""
    from jaxsbw._simulation import sweep as _sweep

    base = jaxsbw.paper_params("wet")
    rows = dict(V=[8.0, 34.0, 15.0, 10.0, 28.0], w_amp=[0.005, 0.005, 0.005, 5.0, 0.005])
    # Every controller sample an output sample (dt = ctrl_period): the path is taken only then.
    kw = dict(samples=rows, t1=0.6, chunk_size=2, progress=False)
    engine = jaxsbw.sweep(base, **kw)
    monkeypatch.setattr(_sweep, "BLOCK_MIN_SAMPLES", 0)
    calls = []
    monkeypatch.setattr(_sweep, "_run_block_chunk", lambda *a, f=_sweep._run_block_chunk: calls.append(1) or f(*a))
    blocks = jaxsbw.sweep(base, **kw)
    assert calls  # the block-start path ran
    np.testing.assert_array_equal(blocks.status, engine.status)
    np.testing.assert_array_equal(blocks.ok, [True, True, True, False, True])
    at_limit = engine.metrics["peak_motor_voltage"] >= float(base.v_max) * (1 - 1e-12)
    assert at_limit[[1, 4]].all() and not at_limit[[0, 2]].any()  # both paths are exercised
    for name in engine.metrics:
        np.testing.assert_allclose(blocks.metrics[name], engine.metrics[name], rtol=1e-10, err_msg=name)


def test_block_start_path_is_not_taken_between_output_samples(monkeypatch):
    """With dt = 50 periods the voltage can reach the limit between two output samples (here:
    94.2 V at most on the output grid, 96.0 V at the controller's samples): the block-start
    path, which sees only the output samples, must not be taken."""
    from jaxsbw._simulation import sweep as _sweep

    monkeypatch.setattr(_sweep, "BLOCK_MIN_SAMPLES", 0)
    base = jaxsbw.paper_params("wet", V=12.0, v_max=95.0)
    r = jaxsbw.sweep(base, samples={"V": [12.0]}, t1=1.0, dt=0.05, progress=False, metrics=["peak_motor_voltage"])
    traj = jaxsbw.simulate(base, t1=1.0)
    assert np.max(np.abs(traj.motor_voltage)) == pytest.approx(95.0)  # clipped between output samples
    np.testing.assert_allclose(r.metrics["peak_motor_voltage"], np.max(np.abs(traj.motor_voltage[::50])), rtol=1e-12)


def test_every_reduction_propagates_nan_and_a_nan_signal_fails_the_scenario():
    from jaxsbw._engine import metrics as _metrics

    xs = jnp.array([1.0, jnp.nan, 0.5])
    for reduction in jaxsbw.REDUCTIONS:
        if reduction == "final":
            continue
        # The running accumulator (the engine's loop) and the stored-samples path agree: nan.
        partial = _metrics.neutral(reduction, ())
        for x in xs:
            partial = _metrics.update(reduction, partial, x)
        assert np.isnan(_metrics.finish(reduction, partial, 3)), reduction
        assert np.isnan(_metrics.reduce_samples(reduction, xs)), reduction
    # A road-feel law that returns nan from t = 20 ms: the state stays in bounds (the feedback
    # motor does not act on the plant), the scenario is a failure all the same.
    def law(x):
        return jnp.where(jnp.abs(x[1]) > 1e-4, jnp.nan, 0.0)

    params = jaxsbw.paper_params("dry")
    traj = jaxsbw.simulate(params, t1=0.05, road_feel=law, throw=False)
    assert not traj.ok and "a recorded signal became non-finite" in traj.message
    assert np.all(np.isfinite(traj.state))
    result = jaxsbw.sweep(params, grid={"V": [10.0, 20.0]}, t1=0.05, road_feel=law, progress=False)
    assert not np.any(result.ok) and all("non-finite" in r for r in result.reasons)
    assert np.all(np.isnan(result.metrics["peak_feedback_torque"]))
    # 0.05 s holds no sample after the start transient: the default set leaves that metric out.
    assert "peak_motor_current" not in result.metrics and "peak_motor_current_incl_start" in result.metrics


def test_the_motor_current_after_the_start_transient_keeps_a_nan_of_the_transient():
    from jaxsbw._engine import metrics as _metrics

    t = np.arange(5) * 0.05  # s: 0 .. 0.2, the transient ends at 0.1
    current = np.array([28.5, np.nan, 0.3, -0.4, 0.2])
    signals = dict(motor_current=jnp.asarray(current), delta_ref=jnp.zeros(5), delta_fw=jnp.zeros(5))
    gated = _metrics.with_tracking_error(signals, t=jnp.asarray(t))["motor_current_after_start"]
    # The transient's samples count as zero, but a NaN among them stays a NaN: never 0.4 A.
    assert np.isnan(_metrics.reduce_samples("peak", gated))
    current[1] = 14.6
    gated = _metrics.with_tracking_error({**signals, "motor_current": jnp.asarray(current)}, t=jnp.asarray(t))
    assert float(_metrics.reduce_samples("peak", gated["motor_current_after_start"])) == 0.4


def test_the_motor_current_after_the_start_transient_needs_a_sample_after_it():
    # (test_block_start_path_equals_the_engine checks the block-start path's value of it, and
    # test_every_reduction_propagates_nan that the default set leaves it out at 0.05 s.)
    base = jaxsbw.paper_params("dry")
    with pytest.raises(ValueError, match=r"metric 'peak_motor_current' reduces the samples after the start transient"):
        jaxsbw.sweep(base, t1=0.05, progress=False, metrics=["peak_motor_current"])


@pytest.mark.slow  # 45 s of compiling; the period sweep's refusals run by default
def test_ctrl_period_sweeps_one_program_per_period_and_equals_simulate():
    base = jaxsbw.paper_params("dry")
    rows = dict(ctrl_period=[1e-3, 2e-3, 1e-3, 5e-4], V=[10.0, 12.0, 30.0, 30.0])  # row 2 at the voltage limit
    result = jaxsbw.sweep(base, samples=rows, t1=0.3, progress=False)
    assert result.ok.all() and np.isnan(result.dt)
    np.testing.assert_array_equal(result.params["ctrl_period"], rows["ctrl_period"])
    for i in range(4):
        traj = jaxsbw.simulate(base.replace(**{k: v[i] for k, v in rows.items()}), t1=0.3)
        for name, value in metrics_of(traj).items():
            np.testing.assert_allclose(result.metrics[name][i], value, rtol=1e-10, err_msg=f"row {i} {name}")
    assert result.metrics["peak_motor_voltage"][2] == pytest.approx(base.v_max)
    # The period changes the answer (else the test could not tell the rows apart).
    assert abs(result.metrics["tracking_rms_error"][1] / result.metrics["tracking_rms_error"][0] - 1) > 1e-3
    # On a common output grid the trajectories stack.
    kept = jaxsbw.sweep(base, grid={"ctrl_period": [1e-3, 2e-3]}, t1=0.3, dt=2e-3, keep_trajectories=True,
                        progress=False, metrics=["peak_x2"])
    assert kept.trajectories["x2"].shape == (2, 151) and kept.dt == pytest.approx(2e-3)
    traj = jaxsbw.simulate(base.replace(ctrl_period=2e-3), t1=0.3)
    np.testing.assert_allclose(kept.trajectories["x2"][1], traj.x2, rtol=1e-10, atol=1e-15)


def test_ctrl_period_cannot_be_swept_under_a_transformation():
    with pytest.raises(ValueError, match="under a JAX transformation"):
        jax.grad(lambda T: jnp.sum(jaxsbw.sweep(jaxsbw.paper_params("dry"), samples={"ctrl_period": T[None]}, t1=0.1,
                                                progress=False).metrics["peak_x2"]))(1e-3)


@pytest.mark.parametrize("tire", ["linear", "brush"])
def test_default_chunks_give_every_worker_a_chunk_from_16_scenarios(tire):
    from jaxsbw._simulation.sweep import CHUNK_CAP, default_chunk

    base = jaxsbw.paper_params("dry", tire=tire)
    cap = CHUNK_CAP["linear" if tire == "linear" else "nonlinear"]
    for workers in (1, 2, 4, 16):
        for n in range(1, 3000, 7):
            chunk = default_chunk(n, base, workers)
            assert 1 <= chunk <= cap and chunk & (chunk - 1) == 0  # a power of two
            assert -(-n // chunk) >= min(workers, n), (n, workers, chunk)  # a chunk for every worker
            assert chunk == cap or 2 * chunk * workers > n  # and no smaller than that needs


def test_a_sweep_of_16_scenarios_runs_in_one_chunk_per_core(capsys):
    jaxsbw.sweep(jaxsbw.paper_params("dry"), samples={"V": np.linspace(6, 34, 16)}, t1=0.05, workers=2,
                 metrics=["peak_x2"])
    lines = [x for x in capsys.readouterr().err.splitlines() if "chunk" in x]
    assert len(lines) == 2 and "chunk 2/2 (16/16 scenarios)" in lines[-1]


@pytest.mark.slow  # ~20 s: the handwheel side compiled for a sweep and a simulate; the describe_base test
# below keeps the comment's wording in the default run
def test_a_sweep_driven_by_a_driver_torque_trace_is_simulate_and_its_csv_says_so(tmp_path):
    # Two scenarios of 0.02 s, each with its own driver's torque trace (none, and a 2 N m sine):
    # the rows differ by their traces, each equals simulate with its trace, and the file's
    # comment names the trace instead of the analytic torque.
    base = jaxsbw.paper_params("dry", handwheel="actuator", driver="torque")
    sine = 2.0 * np.sin(2 * np.pi * 10.0 * np.arange(21) * 1e-3)  # N m on the 1 ms grid
    torques = np.stack([np.zeros_like(sine), sine])
    r = jaxsbw.sweep(base, samples={"V": np.array([20.0, 20.0])}, t1=0.02, steering_torque=torques,
                     metrics=["peak_feedback_torque"], progress=False)
    peaks = r.metrics["peak_feedback_torque"]
    traj = jaxsbw.simulate(base.replace(V=20.0), t1=0.02, steering_torque=sine)
    np.testing.assert_allclose(peaks[1], np.max(np.abs(traj.feedback_torque)), rtol=1e-12)
    assert abs(peaks[1] - peaks[0]) > 1e-3 * peaks[1]
    comment = "".join(line for line in r.save(tmp_path, "s")["csv"].read_text().splitlines(True)
                      if line.startswith("#"))
    assert "steering_torque=trace" in comment and "steer_input=trace" in comment
    with pytest.raises(ValueError, match="steering_torque is not allowed with driver='angle'"):
        jaxsbw.sweep(jaxsbw.paper_params("dry"), t1=0.02, steering_torque=sine, progress=False)


@pytest.mark.slow  # the handwheel side compiled for a sweep (about 20 s); the refusals above run by default
def test_cli_sweep_reads_a_driver_torque_trace_in_its_units(tmp_path, capsys):
    # --steering-torque in N cm: the command converts it, sweeps with it, and its CSV names it.
    t = np.arange(21) * 1e-3
    torque = 2.0 * np.sin(2 * np.pi * 10.0 * t)  # N m
    trace = tmp_path / "torque.csv"
    trace.write_text("t [s],T_d [N cm]\n" + "".join(f"{a:.3f},{100 * b:.12g}\n" for a, b in zip(t, torque)))
    out = tmp_path / "out"
    argv = ["sweep", "--param", "V=10,30", "--t1", "0.02", "--set", "handwheel=actuator", "--set", "driver=torque",
            "--steering-torque", str(trace), "--no-plots", "--cache-dir", "none", "--out", str(out)]
    assert main(argv) == 0
    assert "N cm" in capsys.readouterr().out  # it says what it converted
    text = (out / "sweep.csv").read_text()
    assert "steering_torque=trace" in text
    base = jaxsbw.paper_params("dry", handwheel="actuator", driver="torque")
    api = jaxsbw.sweep(base, grid={"V": [10.0, 30.0]}, t1=0.02, steering_torque=torque, progress=False)
    saved = jaxsbw.SweepResult.load(out)
    np.testing.assert_allclose(saved.metrics["peak_feedback_torque"], api.metrics["peak_feedback_torque"], rtol=1e-9)


def test_the_csv_comment_names_a_trace_as_the_input_it_replaces():
    # With steering= or road= traces the analytic input does not run: the file must not say
    # steer_input=sine, nor list the sine's amplitude and frequency as if they had driven it.
    from jaxsbw._simulation.scenarios import describe_base

    base = jaxsbw.paper_params("dry")
    analytic = describe_base(base, {"V": None})
    assert "steer_input=sine" in analytic and " steer_amp=" in analytic and "road_input=sine" in analytic
    steered = describe_base(base, {"V": None}, steering=np.zeros(11))
    assert "steer_input=trace" in steered and "steer_amp=" not in steered and "steer_freq=" not in steered
    assert "road_input=sine" in steered and " w_amp=" in steered and " k2=" in steered and " V=" not in steered
    both = describe_base(base, {}, steering=np.zeros(11), road=np.zeros(11))
    assert "road_input=trace" in both and "w_amp=" not in both and "road_freq=" not in both and " V=" in both
    # sweep passes its traces (tests/test_traces.py checks a sweep's description).
    torqued = describe_base(base.replace(handwheel="actuator", driver="torque"), {}, steering_torque=np.zeros(11))
    assert "steer_input=trace" in torqued and "steering_torque=trace" in torqued and "driver=torque" in torqued
    assert "steer_torque_amp=" not in torqued and "steer_freq=" not in torqued and "road_input=sine" in torqued


def test_bench_chunks_experiment_tables_one_chunk():
    # experiments/bench_chunks.py (docs/sweeps.md's chunk rule) at 8 scenarios of 0.2 s.
    from helpers import load_experiment

    from jaxsbw._simulation.sweep import default_chunk

    rows = load_experiment("bench_chunks").main(tires=("linear",), sizes=(8,), t1=0.2, repeats=1)
    assert set(rows) == {("linear", 8, 8)}
    ms, pick = rows["linear", 8, 8]
    assert ms > 0 and pick == default_chunk(8, jaxsbw.paper_params("dry"), 2) == 4  # every worker a chunk


@pytest.mark.slow  # two programs of the handwheel side; test_metrics_equal_simulate_per_scenario checks the same reductions by default
def test_handwheel_torque_metrics_equal_simulate():
    """`peak_handwheel_torque` and `peak_torsion_bar_torque` of a sweep with the handwheel side
    (hands off but for a driver-torque sine) equal the peaks of `simulate`'s trajectories, and
    differ from each other and from the feedback torque's."""
    base = jaxsbw.paper_params("dry", preset="tuned", handwheel="actuator", driver="torque",
                               steer_torque_amp=2.0, steer_freq=3.0, road_input="flat")
    rows = dict(V=[12.0, 30.0])
    names = ["peak_handwheel_torque", "peak_torsion_bar_torque", "peak_feedback_torque"]
    result = jaxsbw.sweep(base, samples=rows, t1=0.3, metrics=names, progress=False)
    for i, V in enumerate(rows["V"]):
        traj = jaxsbw.simulate(base.replace(V=V), t1=0.3)
        peaks = [np.max(np.abs(np.asarray(getattr(traj, n)))) for n in ("handwheel_torque", "torsion_bar_torque",
                                                                         "feedback_torque")]
        for name, value in zip(names, peaks):
            np.testing.assert_allclose(result.metrics[name][i], value, rtol=1e-12, err_msg=f"{name} V={V}")
        # The driver's own torque: the sine's largest sample.
        assert peaks[0] == pytest.approx(2.0 * np.max(np.abs(np.sin(6 * np.pi * np.asarray(traj.t)))), rel=1e-12)
        assert len({round(float(x), 6) for x in peaks}) == 3


def test_saturating_blocks_experiment_at_the_block_start_test_s_size():
    # experiments/saturating_blocks.py (docs/engine.md) on 8 scenarios of 0.6 s in chunks of
    # 2, the shapes of test_block_start_path_equals_the_engine: the block-start path's metrics
    # are the step loop's, the sweep crosses the voltage limit, every part is timed.
    from helpers import load_experiment

    r = load_experiment("saturating_blocks").main(L=16, repeats=1, t1=0.6, n_scenarios=8, chunk=2)
    assert r["block_start_rel_diff_to_step_loop"] < 1e-9
    assert r["saturating_scenarios"] > 0 and r["switches_max"] > 0
    assert r["blocks_mean"] >= r["blocks_without_switches"]  # a switch only ever adds blocks
    assert all(v > 0 for v in r["ns_per_scenario_sample"].values())


def test_bounds_checked_at_the_end_give_the_per_sample_status(mixed):
    """The linear step's loop checks the divergence bounds once, from the peaks it reduces
    (`MetricsObserver.reduces_bounds`), also when no metric asks for those signals: the same
    statuses, NaN rows and metrics as the `mixed` sweep, whose metrics are held to `simulate`
    (a loop that checks every sample) above."""
    base, full = mixed
    r = jaxsbw.sweep(base, samples=ROWS, t1=T1, chunk_size=CHUNK, progress=False, metrics=["peak_tau_e"])
    np.testing.assert_array_equal(r.status, full.status)
    assert list(r.failures()) == [3] and np.isnan(r.metrics["peak_tau_e"][3])
    np.testing.assert_array_equal(r.metrics["peak_tau_e"], full.metrics["peak_tau_e"])

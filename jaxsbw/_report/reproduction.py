"""`jaxsbw reproduce`: regenerate the paper's tables and figures from the code, with a report.

Everything the paper publishes is set beside what the code computes: Tables 1, 4 and 5 (the
parameters), Tables 2 and 6 (targets and network estimates, with MSEs), Figs. 8-11, and the
inconsistencies of the paper's own numbers (docs/model.md section 12), each found by a computation
rather than asserted.
"""

import time
from pathlib import Path

import jax
import numpy as np

from .._config import VERSION
from .._files import output_set, save_figure, write_csv, write_json, write_text
from .._fitting.dataset import make_dataset, paper_table, split_by_scenario
from .._fitting.training import mse, train_mlp
from .._model.bicycle import bicycle_state_space
from .._model.params import SURFACES, Params, paper_params
from .._model.road_feel import ScaleFactors
from .._simulation.simulate import simulate, simulate_surfaces
from .plots import plot_signal, pyplot, write_paper_figures

# The paper's published figures that a reproduction can be compared with.
PAPER_MSE_A2 = 3e-3  # Section 4.2: "in the order of 3 x 10^-3"
PAPER_PEAK_DIFFERENCE_A = 1.0  # Section 4.2: "a smaller difference in the magnitude of 1 Amps at the peak points"


def _md_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def parameter_tables(out: Path) -> str:
    """Tables 1, 4 and 5 (and the project's own choices) as CSV and Markdown."""
    describe = Params.describe()
    per_surface = {s: paper_params(s) for s in SURFACES}
    rows = []
    for name, info in describe.items():
        values = [float(getattr(per_surface[s], name)) for s in SURFACES]
        shown = f"{values[0]:g}" if len(set(values)) == 1 else " / ".join(f"{v:g}" for v in values)
        rows.append((name, shown, info["unit"], info["source"], info["doc"]))
    header = ("name", "value (dry / wet / icy where they differ)", "unit", "source", "meaning")
    text = "\n".join([",".join(header)] + [",".join(f'"{c}"' for c in row) for row in rows]) + "\n"
    write_text(out / "tables_1_4_5.csv", text)
    return _md_table(header, rows)


def eq48_columns(table) -> dict:
    """Least-squares (a, b, c) of Eq. (48) for every current column of Tables 2 and 6."""
    x = table["inputs"]
    result = {}
    for kind in ("target", "nn"):
        for s in SURFACES:
            y = table[f"{kind}_{s}"]
            abc, *_ = np.linalg.lstsq(x, y, rcond=None)
            rms = float(np.sqrt(np.mean((x @ abc - y) ** 2)))
            table1 = np.asarray(ScaleFactors.of(paper_params(s)).as_array())
            result[f"{kind}_{s}"] = dict(
                abc=abc.tolist(),
                residual_rms_A=rms,
                can_produce=bool(rms < 1e-4 * float(np.sqrt(np.mean(y**2)))),
                table1_rms_A=float(np.sqrt(np.mean((x @ table1 - y) ** 2))),
            )
    return result


def table6_relations(table) -> dict:
    """How Table 6 (the paper's network estimates) relates to Table 2 (its targets)."""
    # One ratio holds for (almost) every row of every surface; take it over all 51 rows, so
    # that the rows that break it stand out even where they are many (icy).
    typical = float(np.median(np.concatenate([table[f"nn_{s}"] / table[f"target_{s}"] for s in SURFACES])))
    out = {"ratio": typical}
    for s in SURFACES:
        target, nn = table[f"target_{s}"], table[f"nn_{s}"]
        offset = nn - typical * target
        slipped = np.flatnonzero(np.abs(offset) > 1e-3)
        out[s] = dict(
            rows_off_ratio=(slipped + 1).tolist(),  # 1-based, as a reader counts table rows
            offsets_of_those_rows=np.round(offset[slipped], 4).tolist(),
        )
    return out


def tau_e_consistency(table) -> dict:
    """Table 2's tau_e against the bicycle model's steady tau_e for the same front-wheel angle."""

    p = paper_params("dry")
    A, B, C, D = (np.asarray(M) for M in bicycle_state_space(p))
    gain = float((-C @ np.linalg.solve(A, B) + D)[0, 0])  # steady N m per rad of delta_fw
    x = table["inputs"]
    model = gain * x[:, 1]
    return dict(
        steady_tau_e_per_rad_Nm=gain,
        table_tau_e_per_rad_Nm=float(np.median(x[1:, 2] / x[1:, 1])),
        table_max_delta_fw_rad=float(x[:, 1].max()),
        table_max_tau_e_Nm=float(x[:, 2].max()),
        model_tau_e_at_table_max_Nm=float(model.max()),
        Cf_trail_Nm_per_rad=float(p.Cf * (p.tp + p.tm)),
    )


def reproduce_tables_2_and_6(out: Path, *, max_steps: int, seed: int, log) -> dict:
    """Train the paper's network (3-10-1 tanh, LM) on the 17 published points per surface."""


    table = paper_table()
    x = table["inputs"]
    ours, res = {}, {}
    for s in SURFACES:
        log(f"  Tables 2/6: training on the 17 points of {s} ...")
        model, _ = train_mlp(x, table[f"target_{s}"], method="lm", seed=seed, max_steps=max_steps, patience=max_steps)
        ours[s] = np.asarray(jax.vmap(model)(x))
        y = table[f"target_{s}"]
        res[s] = dict(
            ours_mse_A2=float(np.mean((ours[s] - y) ** 2)),
            paper_mse_A2=float(np.mean((table[f"nn_{s}"] - y) ** 2)),
        )
    columns = {"x2_cm": x[:, 0], "delta_fw_rad": x[:, 1], "tau_e_Nm": x[:, 2]}
    for s in SURFACES:
        columns[f"target_{s}_A"] = table[f"target_{s}"]
        columns[f"paper_nn_{s}_A"] = table[f"nn_{s}"]
        columns[f"ours_{s}_A"] = ours[s]
    write_csv(out / "tables_2_and_6.csv", columns, comment="Table 2 targets, Table 6 (paper's network), ours")
    return dict(table=table, ours=ours, mse=res)


# The training goal of the Fig. 10 networks, as a fraction of the targets' variance: an RMS
# residual of 1e-8 of the currents' spread (a few microamperes on currents of hundreds of
# amperes, five orders below the paper's 1 A at the peaks). LM reaches it in about 120-130
# steps on the default data set; without a goal it runs out its 400 steps while the MSE still
# creeps down, far above round-off, and warns that it did not converge.
NETWORK_GOAL_RELATIVE_MSE = 1e-16


def train_surface_networks(*, n_scenarios, t1, max_steps, seed, log) -> dict:
    """One paper-sized network per surface, trained by LM on simulated Eq. (48) currents, until
    its training MSE reaches `NETWORK_GOAL_RELATIVE_MSE` of the targets' variance (A^2)."""

    nets = {}
    for k, s in enumerate(SURFACES):
        log(f"  simulated data: {n_scenarios} scenarios of {t1:g} s on {s}, training (LM, at most {max_steps} "
            "steps) ...")
        x, y = make_dataset(s, n_scenarios=n_scenarios, t1=t1, seed=seed + k, subsample=10)
        train, val, test = split_by_scenario(x, y, n_scenarios=n_scenarios, seed=seed)
        goal = NETWORK_GOAL_RELATIVE_MSE * float(np.var(train[1]))
        model, hist = train_mlp(*train, method="lm", validation=val, seed=seed, max_steps=max_steps,
                                patience=max_steps, target_mse=goal)
        nets[s] = dict(model=model, history=hist, test_mse_A2=mse(model, *test), target_std_A=float(np.std(y)),
                       goal_mse_A2=goal, steps=int(hist.iteration[-1]), stop_reason=hist.stop_reason,
                       train_time_s=float(hist.wall_time[-1]), compile_time_s=hist.compile_time)
    return nets


def _fig10(out: Path, nets, t1, seed):
    """Fig. 10 kind: target and network current on a training-like and a validation manoeuvre."""

    plt = pyplot()
    model = nets["dry"]["model"]
    cases = [("default manoeuvre", paper_params("dry")),
             ("validation manoeuvre (V=18 m/s, 0.8 Hz, 2 Hz road)",
              paper_params("dry", V=18.0, steer_freq=0.8, road_freq=2.0, steer_amp=0.3))]
    fig, axes = plt.subplots(len(cases), 1, figsize=(8, 6), sharex=True)
    peak_diff = []
    for ax, (label, params) in zip(axes, cases):
        ref = simulate(params, t1=t1)
        net = simulate(params, t1=t1, road_feel=model)
        ax.plot(ref.t, ref.road_feel_current, label="target, Eq. (48)")
        ax.plot(net.t, net.road_feel_current, "--", label="network")
        ax.set_ylabel("current [A]")
        ax.set_title(f"dry, {label}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        peak_diff.append(float(np.max(np.abs(net.road_feel_current - ref.road_feel_current))))
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    save_figure(fig, out / "fig10_network_current.png")
    plt.close(fig)
    return peak_diff


def _fig11(out: Path, nets, t1):

    batch = simulate_surfaces(t1=t1, road_feel=[nets[s]["model"] for s in SURFACES])
    plot_signal(batch, list(SURFACES), "feedback_torque", "T_fb [N m]",
                "Feedback torque by surface, network in the loop (Fig. 11)", out / "fig11_feedback_torque_network.png")
    return {s: float(np.max(np.abs(batch.feedback_torque[i]))) for i, s in enumerate(SURFACES)}


def reproduce(out, *, smoke: bool = False, seed: int = 0, log=print, argument: str = "out") -> dict:
    """Regenerate Tables 1, 2, 4, 5, 6 and Figs. 8-11 into `out`, with `out/report.md`.

    **Arguments:**

    - `out`: output directory, replaced as a whole by the complete set when the run succeeds
      (a failed or killed run leaves it as it was). It must be new, empty, or an earlier
      jaxsbw run's output (docs/choices.md, "Output files").
    - `smoke`: a seconds-long version (short runs, few training steps) for tests.
    - `seed`: seed of the simulated training data and of the networks' initial weights.
    - `log`: where progress lines go (`print` by default).
    - `argument`: how error messages name `out` (the CLI passes `"--out"`).

    **Returns:** a dict of every number the report quotes.

    **Raises:** `ValueError` if `out` holds files that no jaxsbw run wrote (before any work).
    """

    with output_set(out, "reproduce", argument=argument) as staging:
        summary = _reproduce_into(staging, smoke=smoke, seed=seed, log=log)
    log(f"done in {summary['seconds']:.0f} s: {Path(out) / 'report.md'}")
    return summary


def _reproduce_into(out: Path, *, smoke: bool, seed: int, log) -> dict:

    start = time.perf_counter()
    t1 = 2.0 if smoke else 10.0
    size = dict(n_scenarios=4, t1=1.0, max_steps=30) if smoke else dict(n_scenarios=12, t1=3.0, max_steps=400)

    log("[1/5] Tables 1, 4, 5: parameters")
    params_md = parameter_tables(out)

    log(f"[2/5] Figs. 8, 9, 11: simulating the three surfaces for {t1:g} s")
    traj = simulate_surfaces(t1=t1)
    figures = [p.name for p in write_paper_figures(traj, list(SURFACES), out)]
    for i, s in enumerate(SURFACES):
        write_csv(out / f"trajectory_{s}.csv", {k: v[i] for k, v in traj.signals().items()})
    peaks = {s: {k: float(np.max(np.abs(getattr(traj, k)[i])))
                 for k in ("x2", "tau_e", "delta_fw", "road_feel_current", "feedback_torque")}
             for i, s in enumerate(SURFACES)}

    log("[3/5] Tables 2 and 6: the paper's 17 points")
    tables = reproduce_tables_2_and_6(out, max_steps=60 if smoke else 400, seed=seed, log=log)
    columns = eq48_columns(tables["table"])
    relations = table6_relations(tables["table"])
    tau = tau_e_consistency(tables["table"])

    log("[4/5] Fig. 10: networks trained on simulated data")
    nets = train_surface_networks(seed=seed, log=log, **size)
    fig10_peak = _fig10(out, nets, t1, seed)

    log("[5/5] Fig. 11 with the networks in the loop, and the report")
    fig11_peaks = _fig11(out, nets, t1)
    figures += ["fig10_network_current.png", "fig11_feedback_torque_network.png"]

    summary = dict(
        smoke=smoke,
        seconds=None,
        peaks=peaks,
        tables_2_and_6_mse=tables["mse"],
        eq48_columns=columns,
        table6_relations=relations,
        tau_e_consistency=tau,
        networks={s: {k: v for k, v in n.items() if k not in ("model", "history")} for s, n in nets.items()},
        fig10_peak_difference_A=fig10_peak,
        fig11_peak_feedback_torque_Nm=fig11_peaks,
        figures=figures,
    )
    summary["seconds"] = time.perf_counter() - start
    write_text(out / "report.md", _report(summary, params_md, tables))
    write_json(out / "summary.json", summary)
    return summary


def _report(s, params_md, tables) -> str:

    t = tables["table"]
    mse = s["tables_2_and_6_mse"]
    rows = []
    for i in range(len(t["inputs"])):
        x2, d, tau = t["inputs"][i]
        cells = [f"{x2:.4f}", f"{d:.4f}", f"{tau:.4f}"]
        for surface in SURFACES:
            cells += [f"{t[f'target_{surface}'][i]:.4f}", f"{t[f'nn_{surface}'][i]:.4f}", f"{tables['ours'][surface][i]:.4f}"]
        rows.append(cells)
    header = ["X2 [cm]", "delta_fw [rad]", "tau_e [N m]"] + [
        f"{surface} {k}" for surface in SURFACES for k in ("target", "paper", "ours")]
    col = s["eq48_columns"]
    rel = s["table6_relations"]
    tau = s["tau_e_consistency"]
    nets = s["networks"]
    lines = [
        "# Reproduction of the paper's tables and figures",
        "",
        f"Generated by `jaxsbw reproduce` (jaxsbw {VERSION}) in {s['seconds']:.0f} s"
        + (" (smoke size: short runs, few training steps)." if s["smoke"] else "."),
        "",
        "## Tables 1, 4 and 5: the parameters used",
        "",
        params_md,
        "",
        "## Tables 2 and 6: targets and network estimates",
        "",
        "The paper's 3-10-1 tanh network, trained here by Levenberg-Marquardt on the 17 published",
        "points of each surface (Table 2's targets), beside the paper's own estimates (Table 6).",
        "",
        _md_table(header, rows),
        "",
        _md_table(
            ["surface", "MSE ours [A^2]", "MSE paper's Table 6 [A^2]", "paper's stated MSE [A^2]"],
            [(x, f"{mse[x]['ours_mse_A2']:.3g}", f"{mse[x]['paper_mse_A2']:.3g}", f"{PAPER_MSE_A2:g}") for x in SURFACES],
        ),
        "",
        "With 51 weights for 17 points the network interpolates; the MSE says only that training",
        "converged. The paper's Table 6 MSE for icy is dominated by the rows listed below.",
        "",
        "## Networks trained on simulated data (Fig. 10)",
        "",
        _md_table(
            ["surface", "held-out MSE [A^2]", "target std [A]", "goal MSE [A^2]", "LM steps", "stopped on",
             "LM train time [s]", "compile [s]"],
            [(x, f"{nets[x]['test_mse_A2']:.3g}", f"{nets[x]['target_std_A']:.4g}", f"{nets[x]['goal_mse_A2']:.3g}",
              f"{nets[x]['steps']}", nets[x]["stop_reason"], f"{nets[x]['train_time_s']:.1f}",
              f"{nets[x]['compile_time_s']:.1f}") for x in SURFACES],
        ),
        "",
        f"Each network trains until its training MSE reaches {NETWORK_GOAL_RELATIVE_MSE:g} of its targets' "
        "variance (an RMS residual of 1e-8 of their spread), within the step budget.",
        "",
        f"Paper: MSE about {PAPER_MSE_A2:g} A^2 and a difference of about {PAPER_PEAK_DIFFERENCE_A:g} A at the "
        f"peaks. Ours, network in the loop on the dry road: largest difference "
        f"{s['fig10_peak_difference_A'][0]:.3g} A (default manoeuvre) and {s['fig10_peak_difference_A'][1]:.3g} A "
        "(a manoeuvre outside the training draws), on currents of hundreds of amperes (below).",
        "",
        "![Fig. 10](fig10_network_current.png)",
        "",
        "## Figs. 8, 9 and 11",
        "",
        "![Fig. 8](fig8_road_profiles.png)",
        "![Fig. 9a](fig9a_steering.png)",
        "![Fig. 9b](fig9b_vertical_displacement.png)",
        "![Fig. 9c](fig9c_aligning_moment.png)",
        "![Fig. 11, Eq. (48)](fig11_feedback_torque.png)",
        "![Fig. 11, network in the loop](fig11_feedback_torque_network.png)",
        "",
        _md_table(
            ["surface", "peak X2 [cm]", "peak tau_e [N m]", "peak current [A]", "peak feedback torque [N m]",
             "same, network in the loop [N m]"],
            [(x, f"{100 * s['peaks'][x]['x2']:.3g}", f"{s['peaks'][x]['tau_e']:.4g}",
              f"{s['peaks'][x]['road_feel_current']:.4g}", f"{s['peaks'][x]['feedback_torque']:.4g}",
              f"{s['fig11_peak_feedback_torque_Nm'][x]:.4g}") for x in SURFACES],
        ),
        "",
        "As in the paper's Fig. 11 the feedback torque differs by surface (dry > wet > icy, set by",
        "Table 1's factors); unlike the paper's, its magnitude is that of Eq. (48) applied to the",
        "paper's own models, see below.",
        "",
        "## The paper's inconsistencies, as the code finds them (docs/model.md section 12)",
        "",
        "Least-squares fit of Eq. (48), I = a X2 + b delta_fw + c tau_e, to each current column:",
        "",
        _md_table(
            ["column", "best (a, b, c)", "residual RMS [A]", "Eq. (48) can produce it", "RMS with Table 1's factors [A]"],
            [(k, "(" + ", ".join(f"{v:.5g}" for v in c["abc"]) + ")", f"{c['residual_rms_A']:.3g}",
              "yes" if c["can_produce"] else "no", f"{c['table1_rms_A']:.3g}") for k, c in col.items()],
        ),
        "",
        "- Only the wet columns are linear in the inputs, with a = b = c = 0.6, not Table 1's wet",
        "  factors (3.5, 4, 7). No (a, b, c) produces the dry or icy columns.",
        f"- Every Table 6 estimate is its Table 2 target times {rel['ratio']:.6f}, except "
        + "; ".join(f"{x} rows {rel[x]['rows_off_ratio']} (offsets {rel[x]['offsets_of_those_rows']} A)"
                    for x in SURFACES if rel[x]["rows_off_ratio"])
        + " - a digit slip in one of the two tables.",
        f"- Table 2's tau_e is about {tau['table_tau_e_per_rad_Nm']:.3g} N m per rad of delta_fw and reaches "
        f"{tau['table_max_tau_e_Nm']:.3g} N m at delta_fw = {tau['table_max_delta_fw_rad']:.3g} rad. The paper's "
        f"bicycle model (Cf (tp + tm) = {tau['Cf_trail_Nm_per_rad']:.0f} N m/rad of front slip) gives "
        f"{tau['steady_tau_e_per_rad_Nm']:.4g} N m per rad in steady state at V = 10 m/s, "
        f"{tau['model_tau_e_at_table_max_Nm']:.4g} N m at the table's largest angle.",
        "- Hence Eq. (48) with Table 1's factors and a physically simulated tau_e gives currents of hundreds",
        "  of amperes (table above), not the paper's few amperes. The method and its qualitative result",
        "  reproduce; the magnitudes do not. docs/choices.md records the choices made where the paper is silent.",
        "",
    ]
    return "\n".join(lines)

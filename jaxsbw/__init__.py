"""jaxsbw: a differentiable steer-by-wire road-feel simulator in JAX.

Importing jaxsbw enables JAX's float64 mode (see `jaxsbw._config`). The public API, grouped by
what it is for; docs/modules.md maps the private modules behind it.
"""

# The groups below are the map of the API, so the import sorter leaves their order alone.
# isort: off
from ._config import VERSION  # first: enables float64 before anything else runs

# --- Parameters: the paper's tables, the project's choices, presets -------------------------
from ._model.params import (
    ANTIWINDUP as ANTIWINDUP,
    ROAD_INPUTS as ROAD_INPUTS,
    STEER_INPUTS as STEER_INPUTS,
    SURFACES as SURFACES,
    TIRES as TIRES,
    Params as Params,
    paper_params as paper_params,
    stack_params as stack_params,
)
from ._model.presets import PRESETS as PRESETS, TUNED_SCALE_FACTORS as TUNED_SCALE_FACTORS
from ._model.schedule import (
    INTERPOLATIONS as INTERPOLATIONS,
    FactorSchedule as FactorSchedule,
    scheduled_factors as scheduled_factors,
)

# --- The vehicle models as pure functions: actuator, bicycle, quarter car, tires, loop --------
from ._model.actuator import (
    actuator_energy as actuator_energy,
    actuator_power_balance as actuator_power_balance,
    actuator_state_space as actuator_state_space,
    actuator_vector_field as actuator_vector_field,
)
from ._model.bicycle import (
    aligning_moment as aligning_moment,
    axle_forces as axle_forces,
    axle_loads as axle_loads,
    bicycle_state_space as bicycle_state_space,
    bicycle_vector_field as bicycle_vector_field,
)
from ._model.quarter_car import (
    quarter_car_state_space as quarter_car_state_space,
    quarter_car_vector_field as quarter_car_vector_field,
)
from ._model.tire import (
    AbstractTire as AbstractTire,
    BrushTire as BrushTire,
    LinearTire as LinearTire,
    MagicFormulaTire as MagicFormulaTire,
    brush_aligning_moment as brush_aligning_moment,
    brush_lateral_force as brush_lateral_force,
    brush_slip_ratio as brush_slip_ratio,
    magic_aligning_moment as magic_aligning_moment,
    magic_lateral_force as magic_lateral_force,
)
from ._model.road_feel import (
    AbstractRoadFeel as AbstractRoadFeel,
    Eq48RoadFeel as Eq48RoadFeel,
    NetworkRoadFeel as NetworkRoadFeel,
    SpeedRoadFeel as SpeedRoadFeel,
    PerScenarioRoadFeel as PerScenarioRoadFeel,
    ScaleFactors as ScaleFactors,
    eq48_current as eq48_current,
)
from ._model.loop import (
    SIGNAL_UNITS as SIGNAL_UNITS,
    STATE_NAMES as STATE_NAMES,
    loop_signals as loop_signals,
    plant_vector_field as plant_vector_field,
    state_names as state_names,
)

# --- Simulation: one scenario, the three surfaces, sweeps; results, status and warnings -------
from ._engine.integrator import (
    AbstractIntegrator as AbstractIntegrator,
    Adaptive as Adaptive,
    Exponential as Exponential,
)
from ._simulation.simulate import (
    LOOP_DAMPING_WARNING as LOOP_DAMPING_WARNING,
    SATURATION_WARNING_FRACTION as SATURATION_WARNING_FRACTION,
    SMALL_ANGLE_LIMIT as SMALL_ANGLE_LIMIT,
    ModelLimits as ModelLimits,
    Trajectory as Trajectory,
    simulate as simulate,
    simulate_surfaces as simulate_surfaces,
)
from ._errors import SimulationError as SimulationError, Status as Status
from ._simulation.sweep import sweep as sweep
from ._simulation.sweep_result import SweepResult as SweepResult
from ._engine.metrics import (
    METRIC_SIGNAL_UNITS as METRIC_SIGNAL_UNITS,
    METRICS as METRICS,
    REDUCTIONS as REDUCTIONS,
)
from ._engine.blocks import closed_loop_transition as closed_loop_transition

# --- Inputs: measured traces, ISO 8608 roads -------------------------------------------------
from ._simulation.traces import Trace as Trace, read_trace as read_trace, resample as resample
from ._simulation.roads import (
    ISO8608_GD_N0 as ISO8608_GD_N0,
    ROAD_CLASSES as ROAD_CLASSES,
    iso8608_psd as iso8608_psd,
    iso8608_road as iso8608_road,
    iso8608_variance as iso8608_variance,
)

# --- Analyses: frequency response, steady-state handling, step steer ------------------------
from ._simulation.frequency import (
    RESPONSE_OUTPUTS as RESPONSE_OUTPUTS,
    frequency_response as frequency_response,
    gain_unit as gain_unit,
)
from ._simulation.handling import (
    SteadyStateHandling as SteadyStateHandling,
    steady_state_handling as steady_state_handling,
)
from ._simulation.step_steer import (
    STEP_METRIC_UNITS as STEP_METRIC_UNITS,
    STEP_STEER_RAMP_TIME as STEP_STEER_RAMP_TIME,
    step_response_metrics as step_response_metrics,
)

# --- The road-feel network: the MLP, its files, the real-time controller ---------------------
from ._network.mlp import (
    RoadFeelMLP as RoadFeelMLP,
    SurfaceRoadFeel as SurfaceRoadFeel,
    add_scale_factors as add_scale_factors,
    fit_normalisation as fit_normalisation,
    scale_factors as scale_factors,
)
from ._network.serialise import (
    ModelFileError as ModelFileError,
    load_model as load_model,
    save_model as save_model,
)
from ._network.realtime_controller import RoadFeelController as RoadFeelController

# --- Fitting through the simulator: the driver, factors, feel, identification, training ------
from ._fitting.optimise import (
    FIT_METHODS as FIT_METHODS,
    CONVERGED_REASONS as CONVERGED_REASONS,
    STOP_REASONS as STOP_REASONS,
    TRAIN_METHODS as TRAIN_METHODS,
    AbstractFitResult as AbstractFitResult,
    ConvergenceWarning as ConvergenceWarning,
    Optimisation as Optimisation,
    Stationarity as Stationarity,
    make_solver as make_solver,
    optimise as optimise,
)
from ._fitting.scale_factors import (
    FeelObjective as FeelObjective,
    FitResult as FitResult,
    closed_form_factors as closed_form_factors,
    default_feel as default_feel,
    fit_loss as fit_loss,
    fit_scale_factors as fit_scale_factors,
    make_fit_loss as make_fit_loss,
    simulate_factors as simulate_factors,
)
from ._fitting.feel import (
    FEEL_METRIC_UNITS as FEEL_METRIC_UNITS,
    WEAVE_T1 as WEAVE_T1,
    FeelTuning as FeelTuning,
    feel_metrics as feel_metrics,
    feel_metrics_from_signals as feel_metrics_from_signals,
    tune_feel as tune_feel,
    weave_params as weave_params,
)
from ._fitting.feel_schedule import (
    SCHEDULE_TARGETS as SCHEDULE_TARGETS,
    FeelScheduleResult as FeelScheduleResult,
)
from ._fitting.network_feel import (
    NetworkFeelTuning as NetworkFeelTuning,
    tune_network_feel as tune_network_feel,
)
from ._fitting.identification import (
    IDENTIFIABLE as IDENTIFIABLE,
    SysIdResult as SysIdResult,
    identify_parameter as identify_parameter,
)
from ._fitting.dataset import (
    SCENARIO_RANGES as SCENARIO_RANGES,
    make_dataset as make_dataset,
    paper_table as paper_table,
    split_by_scenario as split_by_scenario,
)
from ._fitting.training import TrainHistory as TrainHistory, mse as mse, train_mlp as train_mlp

# --- Plots -----------------------------------------------------------------------------------
from ._report.plots import plot_bode as plot_bode, plot_currents as plot_currents, plot_losses as plot_losses
# isort: on

__version__ = VERSION

"""What each FMU is: its adapter, model name, variable table, data files and model-description settings."""

from __future__ import annotations

from dataclasses import dataclass, field

from fmu_src.fmi.variables import CONTROLLER_VARIABLES, PLANT_VARIABLES, FmuVar, by_causality, defaults
from plant.state import STATE_NAMES


@dataclass(frozen=True)
class FmuSpec:
    """What to build for one FMU.

    The Python modules an FMU ships are not listed here: they are the import closure of
    ``script`` (see :func:`fmu_src.export.sources.source_files`).

    Attributes
    ----------
    key : str
        Short name used by ``--only``.
    script : str
        Adapter script in the ``fmu_src`` package.
    model_name : str
        Name of the Fmi2Slave class = FMU model identifier and file stem.
    table : tuple of FmuVar
        The variable table the slave registers.
    description : str
        Model description text.
    data : tuple of str
        Files the FMU reads at run time besides its modules: glob patterns relative to the
        folder that holds the packages (``fmu_src/mpc/weights/*.npz``); each must match a file.
    capabilities : dict
        CoSimulation flags written to the model description.
    initial_dependencies : dict
        Output name -> parameters its initial value depends on.
    native_sources : tuple of str
        The model's C sources and headers for the native build, in ``fmu_src/export/native/``
        (see :mod:`fmu_src.export.native_build`); empty: no native build of this FMU yet.
    """

    key: str
    script: str
    model_name: str
    table: tuple[FmuVar, ...]
    description: str
    data: tuple[str, ...] = ()
    capabilities: dict[str, bool] = field(default_factory=dict)
    initial_dependencies: dict[str, list[str]] = field(default_factory=dict)
    native_sources: tuple[str, ...] = ()

    @property
    def fmu_name(self) -> str:
        """File name of the FMU."""
        return f"{self.model_name}.fmu"


def _plant_initial_dependencies() -> dict[str, list[str]]:
    """Initial outputs of the plant: each state from the initial-state parameters, airspeed also from wind."""
    angles = ["phi_0", "theta_0", "psi_0"]  # the Euler -> quaternion -> Euler round trip couples them
    deps = {name: [f"{name}_0"] for name in STATE_NAMES}
    for a in ("phi", "theta", "psi"):
        deps[a] = angles
    velocity = ["v_b_x_0", "v_b_y_0", "v_b_z_0", *angles]
    for a in "xyz":
        deps[f"v_n_{a}"] = velocity
    deps["airspeed"] = [*velocity, "wind_n_x", "wind_n_y", "wind_n_z"]
    return deps


def _controller_initial_dependencies() -> dict[str, list[str]]:
    """Initial outputs of the controller (the trim output): parameters only, no inputs."""
    params = [v.name for v in by_causality(CONTROLLER_VARIABLES, "parameter")]
    return {v.name: params for v in by_causality(CONTROLLER_VARIABLES, "output")}


COMMON_FLAGS = {
    "needsExecutionTool": True,  # a Python interpreter with numpy, scipy and osqp
    "canHandleVariableCommunicationStepSize": True,
    "canInterpolateInputs": False,
    "canRunAsynchronuously": False,
    "canBeInstantiatedOnlyOncePerProcess": False,
    "canNotUseMemoryManagementFunctions": True,
    "providesDirectionalDerivative": False,
    "canGetAndSetFMUstate": True,
    "canSerializeFMUstate": True,
}

SPECS: dict[str, FmuSpec] = {
    "controller": FmuSpec(
        key="controller",
        script="fmi/uav_mpc_controller_fmu.py",
        model_name="UavMpcController",
        table=CONTROLLER_VARIABLES,
        description="MPC waypoint-following and collision-avoidance controller of a 6-DoF UAV (SDC model, OSQP); "
        "samples the state at sample_period and outputs the body force and moment",
        # The default network weights (fmu_src.mpc.nn.DEFAULT_WEIGHTS). Not the kernels' C source:
        # the FMU loads the library the kernels step compiled into binaries/ and never compiles.
        data=("fmu_src/mpc/weights/*.npz",),
        capabilities=dict(COMMON_FLAGS),
        initial_dependencies=_controller_initial_dependencies(),
        # The generated ones (OSQP's solver, the QP layout, the constants, the network, the
        # kernels' source) come from fmu_src.export.native_build.controller_generated_files.
        native_sources=(
            "uav_controller_model.c",
            "uav_controller_model.h",
            "mpc_controller.c",
            "mpc_controller.h",
            "mpc_qp.c",
            "mpc_qp.h",
            "mpc_nn.c",
            "mpc_nn.h",
            "guidance.c",
            "guidance.h",
            "gate.c",
            "gate.h",
            "protection.c",
            "protection.h",
            "wind.c",
            "wind.h",
            "rigid_body.c",
            "rigid_body.h",
            "daa.c",
            "daa.h",
        ),
    ),
    "plant": FmuSpec(
        key="plant",
        script="fmi/uav_plant_fmu.py",
        model_name="UavPlant",
        table=PLANT_VARIABLES,
        description="6-DoF rigid-body UAV plant in NED/FRD with quadratic drag (RK4, quaternion state); "
        "inputs F_b, M_b; outputs the 12 states and the airspeed",
        capabilities=dict(COMMON_FLAGS),
        initial_dependencies=_plant_initial_dependencies(),
        native_sources=(
            "uav_plant_model.c",
            "uav_plant_model.h",
            "rigid_body.c",
            "rigid_body.h",
            "dryden.c",
            "dryden.h",
            "numpy_random.c",
            "numpy_random.h",
        ),
    ),
}

#: Default communication step of both FMUs: the controller's default sample period, s.
DEFAULT_STEP = float(defaults(CONTROLLER_VARIABLES)["sample_period"])
#: Stop time of the default experiment of both FMUs, s (``fmpy simulate`` without options).
DEFAULT_STOP_TIME = 20.0

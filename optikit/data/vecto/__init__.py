"""VECTO data: distance-based mission profiles and engineering-mode component files.

* :mod:`optikit.data.vecto.profile` -- optikit's distance-based mission-profile
  CSVs (VECTO's ``.vdri`` mission profiles with SI-named columns) and the driver
  rule converting them to a time trace.  This was the module
  ``optikit.data.vecto``; every name it exported is re-exported here unchanged.
* :mod:`optikit.data.vecto.files` -- readers of VECTO's engineering-mode
  component files (``.vem``/``.vemp``/``.vemo``/``.vemd``, ``.vbat``/``.vbatv``/
  ``.vbatr``/``.vimax``, ``.vgbx``/``.vtlm``, ``.vacc``, ``.vdri``, ``.vsum``).
* :mod:`optikit.data.vecto.job` -- ``.vveh`` vehicles and ``.vecto`` jobs:
  :func:`read_vecto_job` resolves every referenced file and returns one
  :class:`VectoJob` tree.
* ``generic_e2/`` -- VECTO's generic battery-electric truck "E2" (EUPL-1.2,
  unmodified, with its ``PROVENANCE.md``); :data:`GENERIC_E2_JOB` is its job file.
"""

from optikit.data.vecto.profile import (
    A_BRAKE_DEFAULT_MPS2,
    driver_accel_limit_mps2,
    profile_altitude_m,
    profile_to_cycle,
    read_vecto_csv,
    read_vecto_profile,
    STALL_SPEED_MPS,
    VECTO_COLUMNS,
    VectoProfile,
    vecto_step_grade,
)
from optikit.data.vecto.files import (
    check_map_covers_full_load,
    read_lac_lookup,
    read_vacc,
    read_vbat,
    read_vbatr,
    read_vbatv,
    read_vcdv,
    read_vdri,
    read_vem,
    read_vemd,
    read_vemo,
    read_vemp,
    read_vgbx,
    read_vimax,
    read_vsum,
    read_vtlm,
    VectoAccelerationLimits,
    VectoBatteryFile,
    VectoCdCorrection,
    VectoCurrentLimits,
    VectoCycleError,
    VectoDragCurve,
    VectoDrivingCycle,
    VectoFileError,
    VectoFullLoadCurve,
    VectoGear,
    VectoGearbox,
    VectoLookupCurve,
    VectoLossMap,
    VectoMotorFile,
    VectoMotorVoltageLevel,
    VectoOcvCurve,
    VectoPowerMap,
    VectoResistanceCurve,
    VectoSumFile,
    VectoSumRow,
)
from optikit.data.vecto.job import (
    BUILTIN_CYCLES,
    GENERIC_E2_JOB,
    GRAVITY_MPS2,
    read_vecto_job,
    read_vveh,
    VectoAxle,
    VectoBatteryPack,
    VectoCycleRef,
    VectoElectricMachine,
    VectoJob,
    VectoLookAhead,
    VectoOverSpeed,
    VectoVehicle,
)

__all__ = [
    # profile (the former module optikit.data.vecto)
    "VECTO_COLUMNS", "VectoProfile", "read_vecto_profile", "profile_to_cycle", "read_vecto_csv",
    "driver_accel_limit_mps2", "A_BRAKE_DEFAULT_MPS2", "STALL_SPEED_MPS", "profile_altitude_m", "vecto_step_grade",
    # component files
    "VectoFileError", "VectoCycleError", "VectoFullLoadCurve", "read_vemp", "VectoDragCurve", "read_vemd",
    "VectoPowerMap", "read_vemo", "VectoMotorVoltageLevel", "VectoMotorFile", "read_vem",
    "check_map_covers_full_load", "VectoLossMap", "read_vtlm", "VectoGear", "VectoGearbox", "read_vgbx",
    "VectoOcvCurve", "read_vbatv", "VectoResistanceCurve", "read_vbatr", "VectoCurrentLimits", "read_vimax",
    "VectoBatteryFile", "read_vbat", "VectoAccelerationLimits", "read_vacc", "VectoCdCorrection", "read_vcdv",
    "VectoLookupCurve", "read_lac_lookup", "VectoDrivingCycle", "read_vdri", "VectoSumRow", "VectoSumFile",
    "read_vsum",
    # vehicles and jobs
    "VectoAxle", "VectoElectricMachine", "VectoBatteryPack", "VectoVehicle", "read_vveh", "VectoLookAhead",
    "VectoOverSpeed", "VectoCycleRef", "VectoJob", "read_vecto_job", "BUILTIN_CYCLES", "GENERIC_E2_JOB",
    "GRAVITY_MPS2",
]

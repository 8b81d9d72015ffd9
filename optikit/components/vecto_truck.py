"""A VECTO truck as optikit components: VECTO's road load and a driveline of map-based stages.

Built once from a :class:`~optikit.data.vecto.job.VectoJob` (:func:`vecto_truck_from_job`);
the backward model (:class:`optikit.backward.model.BackwardModel`) dispatches to
the functions here when a problem carries a :class:`VectoTruck`.  Everything is
written for floats, numpy arrays and CasADi symbols; the ratios, the mass, the
wheel radius and C_d·A are arguments (the model's parameters), the maps are data.

Road load (``docs/vecto_models.md`` §1-3)
-----------------------------------------
* Air drag with VECTO's effective drag area ``C_dA_eff(v)``.  Every cross-wind
  mode is ``C_dA_eff(v) = K(v)·C_dA_0 + D(v)``: ``Off`` has ``K = 1, D = 0``;
  ``CdofVEng`` (a ``.vcdv`` factor curve) ``K = F(v), D = 0``; ``CdofVdecl``
  (VECTO's declaration curve) averages ``C_dA_0 + ΔC_dA(β)`` over ten height
  slices and the wind directions 0-180° (``Vehicle_CrossWindCorrection.md``,
  ``DeclarationDataAdapter.GetDeclarationAirResistanceCurve``), which is linear
  in ``C_dA_0``: ``K`` collects the ``(v_x² + v_y²)/v²`` weights, ``D`` the
  ``ΔC_dA(β)`` terms.  So C_d·A stays a differentiable parameter.  The curve is
  tabulated at 60, 65, ... 130 km/h, constant below 60 km/h (VECTO's 0 km/h
  point copies the 60 km/h one) and, unlike VECTO, clamped above 130 km/h
  (VECTO stops there).  The parameter set follows VECTO's rule
  (:func:`cross_wind_parameter_set`): a rigid truck whose ``.vveh`` lists more
  axles than its axle configuration has (E2: four axles on a "4x2") is a rigid
  truck with trailer.
* The drag of an interval with the speeds ``v1, v2`` is VECTO's exact average
  for a constant acceleration, ``P = ρ/8 · C_dA_eff(v̄) (v1+v2)(v1²+v2²)``,
  ``F = P / v̄``; with ``v̄ = (v1+v2)/2`` and ``Δv = v2 - v1`` that is
  ``F = ρ/2 · C_dA_eff(v̄) (v̄² + Δv²/4)`` (:func:`air_drag_force_n`).
* Rolling ``m g RRC cos θ`` with VECTO's load-dependent total RRC (computed
  once, ``VectoVehicle.total_rrc``), zero at standstill (the model's ``moving``
  flag); slope ``m g sin θ``; VECTO's gravity 9.80665 m/s² (both the thesis's eqs 2.1 and 2.3,
  :mod:`optikit.components.vehicle`).
* Rotating masses as translating masses: wheels ``Σ J_wheel / r_w²`` (per-wheel
  inertia × tyres per axle), the gearbox ``J_gbx (i_axle / r_w)²`` and the
  motors' rotors ``count · J_rotor (GR_g / r_w)²`` in gear ``g``
  (:func:`equivalent_mass_kg`).  VECTO adds the rotor's inertia torque at the
  motor shaft, after the stage losses; here it is part of the wheel force
  demand, so it passes through the stage losses (an approximation of the
  order of the loss-map slope times the rotor's share of the kinetic energy:
  below 0.1 % of the battery energy on the E2 missions).

Driveline
---------
One motor entry (``count`` identical motors) at VECTO's position E2 (before a
gearbox of N gears), E3 (at the axle-gear input) or E4 (at the wheels), with its
stage (ratio and efficiency or loss map); the axle gear and the gears each a
:class:`~optikit.components.loss_map.LossMap` or
:class:`~optikit.components.loss_map.EfficiencyStage`.  The model's gear
ratios are the **total** ratios motor to wheel, one per gear (as for the thesis
truck): ``GR_g = i_stage · i_gear_g · i_axle`` (E2), ``i_stage · i_axle`` (E3),
``i_stage`` (E4).  A changed ratio changes one stage, the *variable stage*:
the gear (E2), the axle gear (E3) or the motor's stage (E4); its loss map is
kept in its own input coordinates (the scaling law of a changed ratio: the
same torque loss at the same input speed and torque).  The motor torque scale
``s`` of the sizing studies multiplies the motor count (VECTO's own law for
``Count``: torques and losses ×count at equal speed).

Backward (wheel to motor) each stage is one direct lookup
(:func:`~optikit.components.loss_map.input_torque_nm`); forward (the
envelope) the forward tables (:func:`~optikit.components.loss_map.output_torque_nm`).
A gearbox of several gears evaluates every gear's map and selects by the
whole-number gear (as :func:`~optikit.components.transmission.ratio_of_gear`).
"""

# Size: about 600 lines, over the 600 of the style guide: the VECTO truck as components: its road load (cross-wind
# CdA), the driveline stages, the battery and the problem sections built from a job.

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from optikit.components import battery_map, loss_map as lm, motor_map as mm
from optikit.components.interp import Table1D, interp1
from optikit.config import MotorThermal
from optikit.errors import ConfigError
from optikit.nonsmooth import fmin
from optikit.units import KMH_PER_MPS

__all__ = [
    "CROSS_WIND_SETS", "cross_wind_parameter_set", "cross_wind_tables", "VectoRoad", "VectoDriveline", "VectoTruck",
    "vecto_truck_from_job", "drag_area_m2", "air_drag_force_n",
    "equivalent_mass_kg", "gear_indicators", "driveline_with_ratios", "motor_speed_rad_s",
    "backward_chain", "forward_wheel_torque_nm", "scaled_battery", "AIR_DENSITY_KG_M3", "GRAVITY_MPS2",
]

#: VECTO's air density (``DeclarationData.AirDensity``). [kg/m³]
AIR_DENSITY_KG_M3 = 1.188
#: VECTO's gravity (``DeclarationData.GravityAccelleration``). [m/s²]
GRAVITY_MPS2 = 9.80665

#: ΔC_dA(β) = a1 β + a2 β² + a3 β³ (β in degrees, m²) by parameter set (``Vehicle_CrossWindCorrection.md``,
#: ``VCDV_parameters.csv``; the two medium-lorry sets as quoted by secondary sources, see docs/vecto_models.md §1.1).
CROSS_WIND_SETS = {
    "RigidSolo": (0.013526, 0.017746, -0.000666),
    "RigidTrailer": (0.017125, 0.072275, -0.004148),
    "TractorSemitrailer": (0.030042, 0.040817, -0.002130),
    "CoachBus": (-0.000794, 0.021090, -0.001090),
    "MediumLorriesRigid": (-0.0015, 0.0086, -0.00029),
    "MediumLorriesVan": (0.0032, 0.00532, -0.00028),
}

# VECTO's cross-wind integration settings (Constants.cs, SimulationSettings.CrosswindCorrection; Physics.cs)
_CW_SPEEDS_KMH = tuple(range(60, 131, 5))
_CW_HEIGHT_PCT = tuple(range(5, 100, 10))
_CW_ALPHA_DEG = tuple(range(0, 181, 10))
_BASE_WIND_MPS, _BASE_WIND_HEIGHT_M, _HELLMANN = 3.0, 4.0, 0.2
#: Segment height VECTO takes when the .vveh gives none (lorries: segment table; here its fallback). [m]
_DEFAULT_HEIGHT_M = 4.0


def cross_wind_parameter_set(category: str, axle_configuration: str, n_axles: int,
                             max_mass_kg: float | None) -> str:
    """VECTO's cross-wind parameter set for a vehicle (``GetAirdragParameterSet``).

    Van: MediumLorriesVan; rigid truck up to 7.4 t: MediumLorriesRigid; rigid
    truck with more axles listed than its axle configuration has:
    RigidTrailer; other rigid trucks: RigidSolo; tractor: TractorSemitrailer;
    city bus and coach: CoachBus.
    """
    cat = category.lower()
    if cat == "van":
        return "MediumLorriesVan"
    if cat in ("tractor",):
        return "TractorSemitrailer"
    if cat in ("citybus", "coach", "interurbanbus"):
        return "CoachBus"
    if cat == "rigidtruck":
        if max_mass_kg is not None and max_mass_kg <= 7400.0:
            return "MediumLorriesRigid"
        try:
            cfg_axles = int(axle_configuration.lower().split("x")[0]) // 2
        except (ValueError, IndexError):
            cfg_axles = n_axles
        return "RigidTrailer" if n_axles > cfg_axles else "RigidSolo"
    raise ConfigError(f"vehicle category '{category}' has no cross-wind parameter set; allowed: RigidTruck, "
                      "Tractor, Van, CityBus, Coach")


def cross_wind_tables(set_name: str, height_m: float) -> tuple[Table1D, Table1D]:
    """``(K, D)`` with ``C_dA_eff(v) = K(v)·C_dA_0 + D(v)``: VECTO's declaration cross-wind curve.

    Speeds 60-130 km/h in 5 km/h steps and a 0 km/h point equal to 60 km/h;
    ten height slices (5, 15, ... 95 % of ``height_m``, weight 0.1 each) with
    the Hellmann wind profile ``3 m/s (h/4 m)^0.2``; wind directions 0-180° in
    10° steps (trapezoid weights).  [-], [m²]
    """
    a1, a2, a3 = CROSS_WIND_SETS[set_name]
    ks, ds = [], []
    for v_kmh in _CW_SPEEDS_KMH:
        v = v_kmh / KMH_PER_MPS
        k = d = 0.0
        for hp in _CW_HEIGHT_PCT:
            v_w = _BASE_WIND_MPS * (hp / 100.0 * height_m / _BASE_WIND_HEIGHT_M) ** _HELLMANN
            for al in _CW_ALPHA_DEG:
                vx = v + v_w * math.cos(math.radians(al))
                vy = v_w * math.sin(math.radians(al))
                beta = math.degrees(math.atan(vy / vx))
                w = 0.1 * (5.0 if al in (0, 180) else 10.0) / 180.0 * (vx * vx + vy * vy) / (v * v)
                k += w
                d += w * (a1 * beta + a2 * beta ** 2 + a3 * beta ** 3)
        ks.append(k)
        ds.append(d)
    x = np.array([0.0] + [s / KMH_PER_MPS for s in _CW_SPEEDS_KMH])
    return Table1D(x, np.array([ks[0]] + ks), "cdv_k"), Table1D(x, np.array([ds[0]] + ds), "cdv_d")


@dataclass(frozen=True, eq=False)
class VectoRoad:
    """VECTO's road-load model of one vehicle (besides mass, RRC, C_d·A, ρ: the model's parameters).

    Attributes
    ----------
    cd_mode
        "off", "declaration" (``CdofVdecl``) or "speed_dependent" (``CdofVEng``).
    cd_set
        Cross-wind parameter set of "declaration", else "".
    cd_k, cd_d
        ``C_dA_eff(v) = K(v)·C_dA_0 + D(v)`` (None: ``K = 1``, ``D = 0``). [-], [m²]
    wheel_inertia_kgm2
        Inertia of all wheels. [kg·m²]
    gearbox_inertia_kgm2
        Gearbox inertia at its output. [kg·m²]
    gravity_mps2
        VECTO's gravity. [m/s²]
    """

    cd_mode: str
    cd_set: str
    cd_k: Table1D | None
    cd_d: Table1D | None
    wheel_inertia_kgm2: float
    gearbox_inertia_kgm2: float = 0.0
    gravity_mps2: float = GRAVITY_MPS2


def drag_area_m2(road: VectoRoad, cd_a0_m2, speed_mps):
    """Effective drag area ``K(v)·C_dA_0 + D(v)`` at ``speed_mps``. [m²]"""
    if road.cd_k is None:
        return cd_a0_m2 + 0.0 * speed_mps
    out = interp1(road.cd_k, speed_mps, 1.0) * cd_a0_m2
    if road.cd_d is not None:
        out = out + interp1(road.cd_d, speed_mps, 1.0)
    return out


def air_drag_force_n(road: VectoRoad, cd_a0_m2, air_density_kg_m3, speed_mps, dv_mps=0.0):
    """Interval-average air drag force, ``ρ/2 · C_dA_eff(v̄) (v̄² + Δv²/4)`` (VECTO's ``AirDragResistance``). [N]

    Parameters
    ----------
    speed_mps
        Mean speed of the interval, ``(v1 + v2)/2``. [m/s]
    dv_mps
        Speed change over the interval, ``v2 - v1`` (0 for a point). [m/s]
    """
    cda = drag_area_m2(road, cd_a0_m2, speed_mps)
    return 0.5 * air_density_kg_m3 * cda * (speed_mps * speed_mps + 0.25 * dv_mps * dv_mps)


# ============================================================================ driveline

@dataclass(frozen=True, eq=False)
class VectoDriveline:
    """The path from the motors to the wheels.

    Attributes
    ----------
    position
        "E2", "E3" or "E4".
    motor
        The motors with their stage (count, ratio, efficiency or loss map).
    axle
        The axle gear (None at E4).
    gears
        The gearbox gears (E2 only; empty otherwise).
    gear_max_speed_rad_s
        Largest gearbox input speed per gear (inf where the file gives none). [rad/s]
    """

    position: str
    motor: mm.MotorStage
    axle: object | None
    gears: tuple = ()
    gear_max_speed_rad_s: tuple = ()

    @property
    def n_gears(self) -> int:
        return max(1, len(self.gears))

    @property
    def total_ratios(self) -> tuple:
        """Motor to wheel ratio per gear. [-]"""
        base = self.motor.stage.ratio * (self.axle.ratio if self.axle is not None else 1.0)
        if self.gears:
            return tuple(base * g.ratio for g in self.gears)
        return (base,)

    @property
    def variable_stage(self) -> str:
        """Which stage a changed total ratio changes: 'gear', 'axle' or 'motor'."""
        if self.gears:
            return "gear"
        return "axle" if self.axle is not None else "motor"


def _with_ratio(stage, ratio):
    return dataclasses.replace(stage, ratio=ratio)


def driveline_with_ratios(dl: VectoDriveline, total_ratios, torque_scale=1.0) -> VectoDriveline:
    """The driveline with the given total ratios (one per gear; symbols allowed) and motor count × ``torque_scale``.

    Fewer ratios than gears keep the first gears (a single ratio: the first gear's loss map at that ratio,
    the E2 single-speed reference of docs/study-gearbox.md).  More ratios than the gearbox file has gears
    raise :class:`~optikit.errors.ConfigError`: a gear without a loss map has no physics (a gearbox file
    listing more gears is the remedy, e.g. ``generic_e2/AMT_3speed_derived.vgbx``).
    """
    total_ratios = list(total_ratios)
    motor = dataclasses.replace(dl.motor, count=dl.motor.count * torque_scale)
    if dl.variable_stage == "gear":
        if len(total_ratios) > len(dl.gears):
            raise ConfigError(f"{len(total_ratios)} gear ratios for a VECTO gearbox of {len(dl.gears)} gears: "
                              "each gear needs its loss map; give a gearbox file with that many gears (e.g. "
                              "optikit/data/vecto/generic_e2/BEV_ENG_3speed_derived.vecto, three gears)")
        fixed = dl.motor.stage.ratio * dl.axle.ratio
        gears = tuple(_with_ratio(g, r / fixed) for g, r in zip(dl.gears, total_ratios))
        return dataclasses.replace(dl, motor=motor, gears=gears)
    if dl.variable_stage == "axle":
        return dataclasses.replace(dl, motor=motor, axle=_with_ratio(dl.axle, total_ratios[0] / dl.motor.stage.ratio))
    return dataclasses.replace(dl, motor=dataclasses.replace(motor, stage=_with_ratio(dl.motor.stage,
                                                                                       total_ratios[0])))


def gear_indicators(gear, n_gears: int) -> list:
    """1 for the whole-number gear ``gear`` (0 = first), else 0, per gear (floats, arrays or symbols)."""
    if n_gears == 1:
        return [1.0 + 0.0 * gear]
    return [(gear > g - 0.5) * (gear < g + 0.5) for g in range(n_gears)]


def _select(weights, values):
    out = weights[0] * values[0]
    for w, x in zip(weights[1:], values[1:]):
        out = out + w * x
    return out


def _total_ratio(dl: VectoDriveline, w) -> object:
    return _select(w, list(dl.total_ratios))


def motor_speed_rad_s(dl: VectoDriveline, speed_mps, wheel_radius_m, gear):
    """Motor speed ``v / r_w · GR_g``. [rad/s]"""
    return speed_mps / wheel_radius_m * _total_ratio(dl, gear_indicators(gear, dl.n_gears))


def max_motor_speed_rad_s(dl: VectoDriveline, gear):
    """Largest motor speed in ``gear``: the motor's, or the gear's input limit referred to the motor. [rad/s]"""
    w = gear_indicators(gear, dl.n_gears)
    lim = dl.motor.motor.max_speed_rad_s
    if dl.gears and any(math.isfinite(s) for s in dl.gear_max_speed_rad_s):
        gear_lim = _select(w, [min(s * dl.motor.stage.ratio, 1e12) for s in dl.gear_max_speed_rad_s])
        return fmin(lim + 0.0 * gear_lim, gear_lim, 10.0)
    return lim + 0.0 * _select(w, [0.0] * dl.n_gears)


def equivalent_mass_kg(dl: VectoDriveline, road: VectoRoad, mass_kg, wheel_radius_m, gear):
    """Vehicle mass plus the rotating masses as translating masses in ``gear``. [kg]

    ``m + (J_wheels + J_gbx i_axle² + count·J_rotor GR_g²) / r_w²``.
    """
    w = gear_indicators(gear, dl.n_gears)
    gr = _total_ratio(dl, w)
    i_ax = dl.axle.ratio if dl.axle is not None else 1.0
    j_rotor = dl.motor.count * dl.motor.motor.inertia_kgm2
    j = road.wheel_inertia_kgm2 + road.gearbox_inertia_kgm2 * i_ax * i_ax + j_rotor * gr * gr
    return mass_kg + j / (wheel_radius_m * wheel_radius_m)


def backward_chain(dl: VectoDriveline, wheel_torque_nm, wheel_omega_rad_s, gear) -> dict:
    """Wheel to motor: torques, speeds and stage losses for a wheel torque (traction > 0).

    Returns
    -------
    dict with ``motor_torque_nm`` (each motor), ``motor_omega_rad_s``, ``shaft_torque_nm``
    (drivetrain side of the motor stage, all motors), ``loss_axle_w``, ``loss_gearbox_w``,
    ``loss_stage_w`` (>= 0 inside the maps). [N·m], [rad/s], [W]
    """
    w = gear_indicators(gear, dl.n_gears)
    t, om = wheel_torque_nm, wheel_omega_rad_s
    loss_axle = 0.0 * t
    if dl.axle is not None:
        t_in = lm.input_torque_nm(dl.axle, t, om)
        om_in = om * dl.axle.ratio
        loss_axle = (t_in - t / dl.axle.ratio) * om_in
        t, om = t_in, om_in
    loss_gbx = 0.0 * t
    if dl.gears:
        ratio = _select(w, [g.ratio for g in dl.gears])
        t_in = _select(w, [lm.input_torque_nm(g, t, om) for g in dl.gears])
        om_in = om * ratio
        loss_gbx = (t_in - t / ratio) * om_in
        t, om = t_in, om_in
    st = dl.motor.stage
    t_m = lm.input_torque_nm(st, t, om)
    om_m = om * st.ratio
    loss_stage = (t_m - t / st.ratio) * om_m
    return {"motor_torque_nm": t_m / dl.motor.count, "motor_omega_rad_s": om_m, "shaft_torque_nm": t,
            "loss_axle_w": loss_axle, "loss_gearbox_w": loss_gbx, "loss_stage_w": loss_stage}


def forward_wheel_torque_nm(dl: VectoDriveline, motor_torque_nm, wheel_omega_rad_s, gear):
    """Motor to wheel: the wheel torque when each motor gives ``motor_torque_nm`` (forward tables). [N·m]"""
    w = gear_indicators(gear, dl.n_gears)
    om_ax = wheel_omega_rad_s * (dl.axle.ratio if dl.axle is not None else 1.0)
    st = dl.motor.stage
    if dl.gears:
        ratio = _select(w, [g.ratio for g in dl.gears])
        om_gb = om_ax * ratio
        t = lm.output_torque_nm(st, motor_torque_nm * dl.motor.count, om_gb * st.ratio)
        t = _select(w, [lm.output_torque_nm(g, t, om_gb) for g in dl.gears])
    else:
        t = lm.output_torque_nm(st, motor_torque_nm * dl.motor.count, om_ax * st.ratio)
    if dl.axle is not None:
        t = lm.output_torque_nm(dl.axle, t, om_ax)
    return t


def scaled_battery(b: battery_map.MapBattery, factor) -> battery_map.MapBattery:
    """The battery with every pack's capacity × ``factor`` (symbols allowed): the usable-energy parameter."""
    strings = tuple(dataclasses.replace(s, packs=tuple(dataclasses.replace(p, capacity_ah=p.capacity_ah * factor)
                                                       for p in s.packs)) for s in b.strings)
    return dataclasses.replace(b, strings=strings)


# ============================================================================ the truck

@dataclass(frozen=True, eq=False)
class VectoTruck:
    """A VECTO job as optikit components.

    Attributes
    ----------
    name
        Job name.
    source
        The job file.
    road
        Road-load model (cross-wind curve, inertias, gravity).
    driveline
        Motors, stages, gears.
    battery
        The map battery (all packs).
    mass_kg, rrc, cd_a0_m2, r_dyn_m, air_density_kg_m3, aux_power_w
        The vehicle's values that become model parameters. [kg], [-], [m²], [m], [kg/m³], [W]
    job
        The job as read (drivers, cycles, gearbox timers).
    digest
        SHA-1 of the data the model is built from (the structure key uses it).
    """

    name: str
    source: str
    road: VectoRoad
    driveline: VectoDriveline
    battery: battery_map.MapBattery
    mass_kg: float
    rrc: float
    cd_a0_m2: float
    r_dyn_m: float
    air_density_kg_m3: float
    aux_power_w: float
    job: object = field(repr=False, default=None)
    digest: str = ""

    @property
    def n_gears(self) -> int:
        return self.driveline.n_gears


def _digest_of(*objs) -> str:
    h = hashlib.sha1()

    def add(o):
        if isinstance(o, np.ndarray):
            h.update(np.ascontiguousarray(o, dtype=float).tobytes())
        elif dataclasses.is_dataclass(o) and not isinstance(o, type):
            h.update(type(o).__name__.encode())
            for f in dataclasses.fields(o):
                if f.name in ("source", "job", "digest", "table", "raw"):
                    continue
                add(getattr(o, f.name))
        elif isinstance(o, (tuple, list)):
            h.update(b"(")
            for x in o:
                add(x)
            h.update(b")")
        elif isinstance(o, float):
            h.update(float.hex(o).encode())
        else:
            h.update(repr(o).encode())

    for o in objs:
        add(o)
    return h.hexdigest()


def _stage_name(prefix: str, k: int) -> str:
    return f"{prefix}{k}"


def vecto_truck_from_job(job) -> VectoTruck:
    """Build the :class:`VectoTruck` of a :class:`~optikit.data.vecto.job.VectoJob`.

    Raises
    ------
    ConfigError
        A layout optikit does not model: several motor entries, the
        ``CdofBeta`` cross-wind mode, a motor at E3 or E4 with gearbox gears.
    """
    veh = job.vehicle
    src = job.source
    if len(veh.electric_machines) != 1:
        positions = ", ".join(m.position for m in veh.electric_machines)
        raise ConfigError(f"the vehicle lists {len(veh.electric_machines)} ElectricMotors entries ({positions}); "
                          "optikit models one entry (any Count of identical motors)", veh.source)
    em = veh.electric_machines[0]
    motor = mm.motor_stage_from_vecto(em, voltage_v=None if len({id(lv.power_map) for lv in
                                                                  em.motor.voltage_levels}) == 1 else
                                      _battery_nominal_voltage(veh), name=f"em_{em.position.lower()}")
    gbx = job.gearbox
    axle = lm.stage_from_vecto_gear(gbx.axle, "axle") if gbx is not None and em.position != "E4" else None
    gears: tuple = ()
    gmax: tuple = ()
    if em.position == "E2":
        gears = tuple(lm.stage_from_vecto_gear(g, _stage_name("gear", g.index)) for g in gbx.gears)
        gmax = tuple(g.max_input_speed_rad_s if g.max_input_speed_rad_s is not None else math.inf
                     for g in gbx.gears)
        if len(gears) > 4:
            raise ConfigError(f"the gearbox has {len(gears)} gears; optikit's model has at most 4", gbx.source)
    driveline = VectoDriveline(em.position, motor, axle, gears, gmax)
    mode = veh.cd_correction_mode
    if mode == "off":
        road_cd = ("off", "", None, None)
    elif mode == "speed_dependent":
        c = veh.cd_correction
        road_cd = ("speed_dependent", "", Table1D(c.speed_mps, c.cd_factor, "cdv_k"), None)
    elif mode == "declaration":
        cset = cross_wind_parameter_set(veh.category, veh.axle_configuration, len(veh.axles), veh.max_mass_kg)
        height = veh.vehicle_height_m if veh.vehicle_height_m is not None else _DEFAULT_HEIGHT_M
        k, d = cross_wind_tables(cset, height)
        road_cd = ("declaration", cset, k, d)
    else:
        raise ConfigError(f"cross-wind mode '{mode}' (CdofBeta) needs measured wind; allowed: Off, CdofVdecl, "
                          "CdofVEng", veh.source)
    road = VectoRoad(*road_cd, wheel_inertia_kgm2=veh.wheel_inertia_kgm2,
                     gearbox_inertia_kgm2=gbx.inertia_kgm2 if gbx is not None and em.position == "E2" else 0.0)
    battery = battery_map.battery_from_vecto(veh.batteries, veh.initial_soc)
    truck = VectoTruck(name=job.name, source=src, road=road, driveline=driveline, battery=battery,
                       mass_kg=veh.total_mass_kg, rrc=veh.total_rrc(), cd_a0_m2=veh.cd_a_m2, r_dyn_m=veh.r_dyn_m,
                       air_density_kg_m3=AIR_DENSITY_KG_M3, aux_power_w=job.aux_electric_power_w, job=job)
    digest = _digest_of(road, driveline, battery, truck.mass_kg, truck.rrc, truck.cd_a0_m2, truck.r_dyn_m)
    return dataclasses.replace(truck, digest=digest)


def _battery_nominal_voltage(veh) -> float:
    return float(battery_map.battery_from_vecto(veh.batteries, veh.initial_soc).nominal_voltage_v)


# ============================================================================ the problem sections

#: Specific mass of the motor stand-in: the thesis ELFA-200, 480 kg / 240 kW (an assumption). [kg/W]
_KG_PER_W = 480.0 / 240e3
#: Name of the motor stand-in a VECTO problem carries in ``Problem.motors``.
MOTOR_SET_NAME = "vecto-em"


def stand_in_motor_fields(truck: VectoTruck) -> dict:
    """Fields of the analytic :class:`~optikit.config.Motor` stand-in of a VECTO truck's motors.

    The model never reads it (it uses the maps); the parts of optikit that
    need an analytic envelope (the studies' requirement checks) do: all the
    motors as one, at the motor shaft: peak torque × count, peak power ×
    count, the max speed.  Loss constants stay at their defaults, unused.
    The mass (VECTO files give none; the vehicle mass includes the motors) is
    an assumption: the thesis ELFA-200's 2 kg per kW of peak power
    (480 kg / 240 kW), used where a study scales the motor.
    """
    m = truck.driveline.motor
    gen = -float(np.min(m.motor.generation_torque.y * m.motor.generation_torque.x))
    # the .vem's overload rating: VECTO's buffer runs on it when the problem selects
    # [motors.<name>.thermal] model = "overload-buffer" (the model reads the ratings from the map motor)
    thermal = MotorThermal(overload_time_s=float(m.motor.overload_time_s) or MotorThermal().overload_time_s,
                           recovery_factor=float(m.motor.overload_recovery_factor))
    return {"name": MOTOR_SET_NAME, "max_torque_nm": m.count * m.motor.peak_torque_nm,
            "peak_power_w": m.count * m.motor.peak_power_w, "regen_power_w": m.count * gen,
            "max_speed_rpm": m.motor.max_speed_rad_s * 60.0 / (2.0 * math.pi),
            "mass_kg": _KG_PER_W * m.count * m.motor.peak_power_w, "thermal": thermal}


def _rated_speed_rad_s(m: mm.MotorMap) -> float:
    """Lowest full-load-curve speed with 99 % of the peak power (the rated speed). [rad/s]"""
    p = m.drive_torque.x * m.drive_torque.y
    return float(m.drive_torque.x[np.flatnonzero(p >= 0.99 * p.max())[0]])


def driveline_efficiency(truck: VectoTruck) -> float:
    """Wheel power over motor shaft power at the motors' rated point in the top gear (maps, forward). [-]

    The one-number efficiency the analytic stand-ins (requirement checks) use;
    the model uses the maps.
    """
    dl = truck.driveline
    m = dl.motor.motor
    g = dl.n_gears - 1
    w_em = min(max(_rated_speed_rad_s(m), 1.0), m.max_speed_rad_s)
    t_em = float(mm.max_torque_nm(m, w_em))
    w_wheel = w_em / dl.total_ratios[g]
    t_wheel = float(forward_wheel_torque_nm(dl, t_em, w_wheel, float(g)))
    return t_wheel * w_wheel / (t_em * dl.motor.count * w_em)


def default_shift_speed_kmh(truck: VectoTruck) -> float:
    """Vehicle speed at which first gear reaches the motors' rated speed (the stand-in shift rule). [km/h]

    Used only where a simple speed rule must stand in for VECTO's efficiency
    shifts (the forward simulator's default shift map); an assumption.
    """
    dl = truck.driveline
    m = dl.motor.motor
    return _rated_speed_rad_s(m) * truck.r_dyn_m / dl.total_ratios[0] * KMH_PER_MPS


def problem_sections(truck: VectoTruck) -> dict:
    """Field values of the problem sections of a VECTO truck (``truck``, ``battery``, ``powertrain``, ``motor``).

    Mass, RRC, C_d·A (as ``frontal_area_m2`` with ``drag_coefficient`` 1),
    r_dyn, ρ, gravity, auxiliaries; the battery's SoC window, initial SoC and
    usable energy; the total ratios, parallel blending with every braking
    demand offered to the motors first (VECTO: the motor recuperates up to its
    limit, friction the rest), no recuperation below 10 km/h with a gearbox
    (VECTO's AMT ``ClutchDisengageWhenHaltingSpeed``, docs/vecto_models.md §4.4).
    """
    dl = truck.driveline
    b = truck.battery
    n = dl.n_gears
    max_mass = truck.job.vehicle.max_mass_kg if truck.job is not None else None
    return {
        "truck": {"name": truck.name, "mass_kg": truck.mass_kg, "gvm_kg": max_mass or truck.mass_kg,
                  "gcm_kg": max_mass or truck.mass_kg, "frontal_area_m2": truck.cd_a0_m2, "drag_coefficient": 1.0,
                  "rolling_resistance": truck.rrc, "wheel_radius_m": truck.r_dyn_m,
                  "air_density_kg_m3": truck.air_density_kg_m3, "gravity_mps2": truck.road.gravity_mps2,
                  "rotating_mass_factor": 1.0, "aux_power_w": truck.aux_power_w},
        "battery": {"name": truck.name + "-battery", "usable_energy_kwh": b.usable_energy_j / 3.6e6,
                    "soc_min": b.soc_min, "soc_max": b.soc_max, "soc_initial": b.initial_soc},
        "powertrain": {"layout": "two-speed" if n == 2 else "single", "motor": MOTOR_SET_NAME,
                       "gear_ratios": tuple(float(r) for r in dl.total_ratios),
                       "gearbox_efficiency": driveline_efficiency(truck),
                       "shift_speed_kmh": default_shift_speed_kmh(truck) if n > 1 else 35.0,
                       "braking": "parallel", "parallel_regen_share": 1.0,
                       "v_min_regen_kmh": 10.0 if dl.gears else 0.0},
        "motor": stand_in_motor_fields(truck),
    }

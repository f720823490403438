"""TableModel: everything derived once from a TableConfig (geometry, force law, mass matrix)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import force_law as fl
from .config import ConfigError, TableConfig, load_parameters
from .geometry import force_allocation, row_matrix, sensor_to_pose
from .mass import combine_bodies, gravity_force_q, mass_matrix, mass_matrix_diagonal


def _frozen(array) -> np.ndarray:
    out = np.array(array, dtype=float)
    out.flags.writeable = False
    return out


class TableModel:
    """Immutable description of one table (optionally with a rigidly mounted workpiece).

    Build it from a validated :class:`~amb_model.config.TableConfig` (``TableModel(config)``)
    or from a parameter file (:func:`load_table`).  Every array is read-only.  Units: m, rad, kg,
    kg m^2, N, N m, A, s.  q = (d_x, d_y, d_z, phi_x, phi_y); F_q = (F_x, F_y, F_z, M_x, M_y).

    Attributes (DESIGN.md)
    ----------------------
    name, sample_time_s (T_S), sensor_filter_s (T_F), command_delay_samples,
    current_loop_tf_s (10,) T_f of (9), current_time_constant_s (10,) T_i = 2 T_f of (10),
    current_time_constant_q_s (5,) T_i per DOF, mass_kg, mass_matrix (5, 5) (32),
    mass_matrix_diagonal (5, 5) (18), stiffness_q (5, 5) K_s = A^T diag(k_s) A,
    force_limit_q (5,), gravity_q (5,), magnet_force_q0 (5,) = A^T F_hyb(0, d_op),
    A_actuators (10, 5), C_sensors (6, 5), J_SB (5, 6), J_BAF (10, 5), k_i_pair (10,),
    k_s_pair (10,), d_op_m, d_lower_m, d_upper_m (10,), clearance_q_m (5,), a, h0, k1, k2 (10,),
    current_limit_a (10,).

    Further attributes
    ------------------
    config : TableConfig
    gravity_m_s2 : float
    rotor_mass_kg, payload_mass_kg, max_payload_kg : float
    r_bc_m : (3,) combined centre of gravity relative to B.
    inertia_kgm2 : (3,) combined (J_x, J_y, J_xy) about B.
    k_i_q : (5,) diag(A^T diag(k_i) A), for reporting per-DOF currents (the paper's k_i).
    sensor_names, actuator_names : tuple of str
    sensor_noise_std_m, sensor_quantisation_m : float; sensor_offset_m : (6,)
    velocity_filter_s : float
    contact_stiffness_n_per_m, contact_damping_n_s_per_m : float
    landed_q_m : (5,) pose resting on the lower safety bearings of the supporting pairs.
    """

    def __init__(self, config: TableConfig, payload=None) -> None:
        self._init_done = False
        if not isinstance(config, TableConfig):
            raise TypeError(f"TableModel: expected a TableConfig, got {type(config).__name__}")
        self.config = config
        c = config
        self.name = str(c["name"])
        self.sample_time_s = float(c["sample_time_s"])
        self.sensor_filter_s = float(c["sensor_filter_s"])
        self.command_delay_samples = int(c["command_delay_samples"])
        self.gravity_m_s2 = float(c["gravity_m_s2"])

        # geometry: rows a = [n, (p x n)_x, (p x n)_y]
        def rows(group):
            pos = np.array([c[f"{group}.position_{ax}_m"] for ax in "xyz"]).T
            dirs = np.array([c[f"{group}.direction_{ax}"] for ax in "xyz"]).T
            return row_matrix(pos, dirs)

        self.sensor_names = tuple(c["sensors.names"])
        self.actuator_names = tuple(c["actuators.names"])
        self.C_sensors = _frozen(rows("sensors"))
        self.A_actuators = _frozen(rows("actuators"))
        self.J_SB = _frozen(sensor_to_pose(self.C_sensors))          # (2)
        self.J_BAF = _frozen(force_allocation(self.A_actuators))     # (3)

        # force law (8) per pair and its linearisation (13)-(14) at (d_op, 0 A)
        p = "actuators."
        self.a = c.array(p + "force_law_a")
        self.h0 = c.array(p + "force_law_h0_a")
        self.k1 = c.array(p + "force_law_k1_m")
        self.k2 = c.array(p + "force_law_k2_m")
        self.d_op_m = c.array(p + "operating_point_m")
        self.d_lower_m = c.array(p + "safety_lower_m")
        self.d_upper_m = c.array(p + "safety_upper_m")
        self.current_limit_a = c.array(p + "current_limit_a")
        self.current_loop_tf_s = c.array(p + "current_loop_tf_s")
        self.current_time_constant_s = _frozen(2.0 * self.current_loop_tf_s)   # (10) T_i = 2 T_f
        law = (self.a, self.h0, self.k1, self.k2)
        k_i, k_s = fl.force_gradients(0.0, self.d_op_m, *law)
        self.k_i_pair = _frozen(k_i)
        self.k_s_pair = _frozen(k_s)
        A = self.A_actuators
        self.stiffness_q = _frozen(A.T @ (self.k_s_pair[:, None] * A))
        self.k_i_q = _frozen(np.diag(A.T @ (self.k_i_pair[:, None] * A)))
        self.magnet_force_q0 = _frozen(A.T @ fl.hybrid_force(0.0, self.d_op_m, *law))
        # T_i per DOF: pairs weighted by their share A_pj J_BAF_pj of DOF j's force
        # (the shares sum to 1 since A^T J_BAF = I).
        weights = np.abs(A * self.J_BAF)
        self.current_time_constant_q_s = _frozen(
            (weights * self.current_time_constant_s[:, None]).sum(0) / weights.sum(0))
        self.force_limit_q = _frozen(self._force_limits())
        self.clearance_q_m = _frozen(self._clearances())
        self.landed_q_m = _frozen(self._landed_pose())

        # sensors
        s = "sensors."
        self.sensor_offset_m = c.array(s + "offset_m")
        self.sensor_noise_std_m = float(c[s + "noise_std_m"])
        self.sensor_quantisation_m = float(c[s + "quantisation_m"])
        self.velocity_filter_s = float(c[s + "velocity_filter_s"])
        self.contact_stiffness_n_per_m = float(c["contact.stiffness_n_per_m"])
        self.contact_damping_n_s_per_m = float(c["contact.damping_n_s_per_m"])

        # mass: rotor plus optional payload (mass, cog, inertia about its cog)
        self.rotor_mass_kg = float(c["rotor.mass_kg"])
        self.max_payload_kg = float(c["payload.max_mass_kg"])
        self.payload_cog_limit_m = _frozen(c["payload.cog_limit_m"])
        self._set_body(payload)

    def _set_body(self, payload) -> None:
        """What follows from the body carried: the rotor alone (`payload` None) or (total
        payload mass, combined mass, cog, inertia about B); the mass matrices (32), (18) and
        the gravity force (31). Ends the construction."""
        c = self.config
        self._payload = payload
        rotor_inertia = np.array([c["rotor.inertia_x_kgm2"], c["rotor.inertia_y_kgm2"],
                                  c["rotor.inertia_xy_kgm2"]])
        rotor_cog = np.array(c["rotor.cog_m"])
        if payload is None:
            self.payload_mass_kg = 0.0
            mass, cog, inertia = self.rotor_mass_kg, rotor_cog, rotor_inertia
        else:
            self.payload_mass_kg = float(payload[0])
            mass, cog, inertia = payload[1], payload[2], payload[3]
        self.mass_kg = float(mass)
        self.r_bc_m = _frozen(cog)
        self.inertia_kgm2 = _frozen(inertia)
        self.mass_matrix = _frozen(mass_matrix(self.mass_kg, self.r_bc_m, self.inertia_kgm2))
        self.mass_matrix_diagonal = _frozen(mass_matrix_diagonal(self.mass_kg, self.inertia_kgm2))
        self.gravity_q = _frozen(gravity_force_q(self.mass_kg, self.r_bc_m, self.gravity_m_s2))
        self._init_done = True

    def __reduce__(self):
        """Pickled as what it is built from (for a worker process)."""
        return TableModel, (self.config, self._payload)

    @classmethod
    def from_config(cls, config: TableConfig) -> TableModel:
        return cls(config)

    def __setattr__(self, name, value):
        if getattr(self, "_init_done", False):
            raise AttributeError(f"TableModel is immutable (tried to set {name!r})")
        object.__setattr__(self, name, value)

    def __repr__(self) -> str:
        return (f"TableModel({self.name!r}, mass_kg={self.mass_kg:g}, "
                f"payload_mass_kg={self.payload_mass_kg:g})")

    # -- derived quantities -------------------------------------------------------------------
    def _force_limits(self) -> np.ndarray:
        """Largest |F_q| per DOF, both signs, that J_BAF allocation makes at (q = 0) with every
        coil within its limit."""
        law = (self.a, self.h0, self.k1, self.k2)
        f0 = fl.hybrid_force(0.0, self.d_op_m, *law)
        f_pos = fl.hybrid_force(self.current_limit_a, self.d_op_m, *law) - f0
        f_neg = f0 - fl.hybrid_force(-self.current_limit_a, self.d_op_m, *law)   # > 0
        limits = np.empty(5)
        for j in range(5):
            v = self.J_BAF[:, j]
            nz = np.abs(v) > 1e-12 * np.abs(v).max()
            up = np.where(v[nz] > 0, f_pos[nz], f_neg[nz]) / np.abs(v[nz])    # s > 0
            down = np.where(v[nz] > 0, f_neg[nz], f_pos[nz]) / np.abs(v[nz])  # s < 0
            limits[j] = min(up.min(), down.min())
        return limits

    def _clearances(self) -> np.ndarray:
        margin = np.minimum(self.d_op_m - self.d_lower_m, self.d_upper_m - self.d_op_m)
        out = np.empty(5)
        for j in range(5):
            col = np.abs(self.A_actuators[:, j])
            nz = col > 1e-12
            out[j] = (margin[nz] / col[nz]).min()
        return out

    def _landed_pose(self) -> np.ndarray:
        """q with the supporting pairs (|n_z| > 0.5) at their lower bearing limits (least
        squares), centering DOF left at 0."""
        supporting = np.abs(self.A_actuators[:, 2]) > 0.5
        cols = [2, 3, 4]
        rows = self.A_actuators[np.ix_(supporting, cols)]
        target = (self.d_lower_m - self.d_op_m)[supporting]
        q = np.zeros(5)
        q[cols] = np.linalg.lstsq(rows, target, rcond=None)[0]
        return q

    # -- functions ----------------------------------------------------------------------------
    def actuator_gap(self, q) -> np.ndarray:
        """Pair positions d = d_op + A q (m), shape (10,)."""
        return self.d_op_m + self.A_actuators @ np.asarray(q, dtype=float)

    def actuator_force(self, i, q) -> np.ndarray:
        """Pair forces F_A = F_hyb(i, d_op + A q) along each pair's direction (N), (8)."""
        return fl.hybrid_force(i, self.actuator_gap(q), self.a, self.h0, self.k1, self.k2)

    def lift_off_current_a(self, q=None) -> np.ndarray:
        """Minimum-norm (J_BAF) coil currents that balance gravity at pose q (default: landed),
        i.e. the currents needed to lift off the lower safety bearings.  Shape (10,), A."""
        q = self.landed_q_m if q is None else np.asarray(q, dtype=float)
        d = self.actuator_gap(q)
        law = (self.a, self.h0, self.k1, self.k2)
        needed_q = -(self.gravity_q + self.A_actuators.T @ fl.hybrid_force(0.0, d, *law))
        current, _ = fl.current_for_force_increment(self.J_BAF @ needed_q, d, *law)
        return current

    def with_payload(self, mass_kg, cog_m=(0.0, 0.0, 0.0), inertia_kgm2=(0.0, 0.0, 0.0)
                     ) -> TableModel:
        """A new model with a workpiece rigidly added.

        Parameters
        ----------
        mass_kg : float
            Workpiece mass (kg), > 0; the total payload may not exceed ``max_payload_kg``.
        cog_m : array_like, shape (3,)
            Workpiece centre of gravity relative to B (m).
        inertia_kgm2 : array_like, shape (3,)
            Workpiece (J_x, J_y, J_xy) about its own centre of gravity (kg m^2).
        """
        mass_kg = float(mass_kg)
        cog = np.asarray(cog_m, dtype=float).reshape(3)
        inertia = np.asarray(inertia_kgm2, dtype=float).reshape(3)
        if not (np.isfinite(mass_kg) and mass_kg > 0.0):
            raise ConfigError("payload mass_kg", "a finite mass > 0 kg", mass_kg)
        total_payload = self.payload_mass_kg + mass_kg
        if total_payload > self.max_payload_kg * (1 + 1e-12):
            raise ConfigError("payload mass_kg",
                              f"a total payload <= table.payload.max_mass_kg = "
                              f"{self.max_payload_kg} kg", total_payload)
        if not (np.all(np.isfinite(cog)) and np.all(np.isfinite(inertia))):
            raise ConfigError("payload cog_m / inertia_kgm2", "finite values",
                              (cog.tolist(), inertia.tolist()))
        limit = self.payload_cog_limit_m
        if np.any(np.abs(cog) > limit):
            raise ConfigError("payload cog_m", f"|x|, |y|, |z| within table.payload.cog_limit_m "
                              f"= {limit.tolist()} m (a workpiece on this table)", cog.tolist())
        if inertia[0] < 0.0 or inertia[1] < 0.0:
            raise ConfigError("payload inertia_kgm2", "J_x, J_y >= 0 kg m^2", inertia.tolist())
        mass, r_bc, j_b = combine_bodies(self.mass_kg, self.r_bc_m, self.inertia_kgm2,
                                         mass_kg, cog, inertia)
        if np.linalg.eigvalsh(mass_matrix(mass, r_bc, j_b)).min() <= 0.0:
            raise ConfigError("payload inertia_kgm2", "a positive definite mass matrix (32)",
                              inertia.tolist())
        # the same as TableModel(self.config, payload=...), in a sixth of its time (0.2 ms
        # against 1.3: a workpiece set live is built in the controller's parameter callback):
        # what does not depend on the body (read-only arrays) shared, the body's part computed
        new = object.__new__(TableModel)
        new.__dict__.update(self.__dict__, _init_done=False)
        new._set_body((total_payload, mass, r_bc, j_b))
        return new


def load_table(path: str | Path) -> TableModel:
    """TableModel of a ROS 2 parameter file (``config/rtp1.yaml``)."""
    return TableModel(TableConfig.from_parameters(load_parameters(path)))

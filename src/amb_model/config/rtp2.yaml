# Rotary table prototype 2 (RTP2, 2 m table) -- ROS 2 parameter file, read by every node
# (--ros-args --params-file config/rtp2.yaml) and by amb_model.load_table without rclpy.
# Every name carries its unit (or says it in the comment). Arrays are flat per-field lists:
# sensors S1..S6 (6 entries), actuator pairs M1..M10 (10 entries: M1-M8 supporting along +z,
# M9 centering along +x, M10 centering along +y). Sources: "paper" = the paper's tables/text,
# "assumption" = chosen here, reasons in docs/model.md. Schema: amb_model.schema.TABLE_PARAMETERS.
/**:
  ros__parameters:
    table:
      name: "RTP2"
      sample_time_s: 0.0005          # paper: T_S = 0.5 ms
      sensor_filter_s: 0.001         # paper: T_F = 1 ms
      command_delay_samples: 1       # assumption: one sample of computation delay
      gravity_m_s2: 9.81
      rotor:
        mass_kg: 2900.0              # assumption: 2 m table, heavier than RTP1 (not given in the paper)
        cog_m: [0.03, -0.02, 0.035]  # assumption: same order as RTP1's Table 2 (r_BC, C relative to B)
        inertia_x_kgm2: 750.0        # assumption: steel disc, 2 m diameter, about B
        inertia_y_kgm2: 750.0        # assumption: symmetric rotor, J_x = J_y (paper, Sec. 3.3)
        inertia_xy_kgm2: 20.0        # assumption: same order as RTP1's Table 2
      payload:
        max_mass_kg: 1900.0          # paper: workpiece of about 1900 kg (Fig. 13)
        cog_limit_m: [1.0, 1.0, 1.0]   # assumption: table radius in x, y; 1 m in z
      # Geometry (assumption, Fig. 2 not legible): B on the rotation axis in the plane of the
      # supporting pole faces (z = 0). Axial sensors S1-S4 at r = 0.82 m on the axes, between the
      # supporting pairs; radial sensors S5 (x), S6 (y) at r = 0.95 m, 50 mm below B.
      sensors:
        names: ["S1", "S2", "S3", "S4", "S5", "S6"]
        position_x_m: [0.82, 0.0, -0.82, 0.0, 0.95, 0.0]
        position_y_m: [0.0, 0.82, 0.0, -0.82, 0.0, 0.95]
        position_z_m: [0.0, 0.0, 0.0, 0.0, -0.05, -0.05]
        direction_x: [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]   # unit direction vectors (dimensionless)
        direction_y: [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        direction_z: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        offset_m: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # assumption: calibrated
        noise_std_m: 5.0e-7          # assumption: 0.5 um RMS
        quantisation_m: 1.0e-7       # assumption: 0.1 um steps
        velocity_filter_s: 0.0005    # assumption: one sample period
      # Supporting pairs M1-M8 at r = 0.80 m, angles 22.5 + 45 k deg, force along +z.
      # Centering pairs M9 (+x), M10 (+y) at r = 0.40 m, 80 mm below B.
      actuators:
        names: ["M1", "M2", "M3", "M4", "M5", "M6", "M7", "M8", "M9", "M10"]
        position_x_m: [0.739104, 0.306147, -0.306147, -0.739104, -0.739104, -0.306147, 0.306147, 0.739104, 0.40, 0.0]
        position_y_m: [0.306147, 0.739104, 0.739104, 0.306147, -0.306147, -0.739104, -0.739104, -0.306147, 0.0, 0.40]
        position_z_m: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.08, -0.08]
        direction_x: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]   # unit direction vectors (dimensionless)
        direction_y: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        direction_z: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        # Force law (8), derived with amb_model.force_law.fit_force_law (python -m
        # amb_model.derivation) from assumed RTP2 targets (the paper gives no RTP2 numbers):
        # z DOF k_i = 1000 N/A, k_s = 175e6 N/m, i.e. per supporting pair k_i = 125 N/A,
        # k_s = 21.875e6 N/m, weight 2900 kg * 9.81 / 8 carried at zero current at
        # x1^b = 0.6 mm, k2 = d_min = 0.5 mm -> k1 = 1.312631 mm, H0 = 139.2024 A,
        # a = 1.606072e-7 N m^2/A^2. Centering pairs (assumption): k_i = 350 N/A,
        # k_s = 35e6 N/m, symmetric at d_op = 0.4 mm, k2 = 0.4 mm -> k1 = 1.2 mm, H0 = 80 A,
        # a = 7e-7 N m^2/A^2.
        force_law_a: [1.606072e-07, 1.606072e-07, 1.606072e-07, 1.606072e-07, 1.606072e-07, 1.606072e-07, 1.606072e-07, 1.606072e-07, 7.0e-07, 7.0e-07]   # N m^2/A^2
        force_law_h0_a: [139.2024, 139.2024, 139.2024, 139.2024, 139.2024, 139.2024, 139.2024, 139.2024, 80.0, 80.0]
        force_law_k1_m: [0.001312631, 0.001312631, 0.001312631, 0.001312631, 0.001312631, 0.001312631, 0.001312631, 0.001312631, 0.0012, 0.0012]
        force_law_k2_m: [0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0004, 0.0004]
        operating_point_m: [0.0006, 0.0006, 0.0006, 0.0006, 0.0006, 0.0006, 0.0006, 0.0006, 0.0004, 0.0004]   # assumption
        # Safety bearings (assumption): 0.1 mm clearance either side of d_op; lift-off from the
        # lower bearing with 1900 kg (centred) then needs at most 39.8 A in one supporting coil
        # (66 % of 60 A).
        safety_lower_m: [0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0003, 0.0003]
        safety_upper_m: [0.0007, 0.0007, 0.0007, 0.0007, 0.0007, 0.0007, 0.0007, 0.0007, 0.0005, 0.0005]
        current_limit_a: [60.0, 60.0, 60.0, 60.0, 60.0, 60.0, 60.0, 60.0, 30.0, 30.0]   # assumption
        current_loop_tf_s: [0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.0003, 0.0003]   # assumption: as RTP1 (paper T_f = 0.22 ms)
      contact:
        stiffness_n_per_m: 2.0e+11   # assumption: per contact (pair and side)
        damping_n_s_per_m: 1.0e+07   # assumption: damping ratio ~0.6 for 2900/8 kg

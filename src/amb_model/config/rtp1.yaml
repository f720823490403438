# Rotary table prototype 1 (RTP1, 1.5 m table) -- ROS 2 parameter file, read by every node
# (--ros-args --params-file config/rtp1.yaml) and by amb_model.load_table without rclpy.
# Every name carries its unit (or says it in the comment). Arrays are flat per-field lists:
# sensors S1..S6 (6 entries), actuator pairs M1..M10 (10 entries: M1-M8 supporting along +z,
# M9 centering along +x, M10 centering along +y). Sources: "paper" = the paper's tables/text,
# "assumption" = chosen here, reasons in docs/model.md. Schema: amb_model.schema.TABLE_PARAMETERS.
/**:
  ros__parameters:
    table:
      name: "RTP1"
      sample_time_s: 0.0005          # paper: T_S = 0.5 ms
      sensor_filter_s: 0.001         # paper: T_F = 1 ms
      command_delay_samples: 1       # assumption: one sample of computation delay
      gravity_m_s2: 9.81
      rotor:
        mass_kg: 1867.0              # paper: Table 1
        cog_m: [-0.05, -0.05, 0.027] # paper: Table 2, r_BC = (r_x, r_y, r_z), C relative to B
        inertia_x_kgm2: 280.0        # assumption: steel disc, 1.5 m diameter, about B
        inertia_y_kgm2: 280.0        # assumption: symmetric rotor, J_x = J_y (paper, Sec. 3.3)
        inertia_xy_kgm2: 36.0        # paper: Table 2
      payload:
        max_mass_kg: 1000.0          # paper: +1000 kg (Fig. 9, 10)
        cog_limit_m: [0.75, 0.75, 1.0]   # assumption: table radius in x, y; 1 m in z
      # Geometry (assumption, Fig. 2 not legible): B on the rotation axis in the plane of the
      # supporting pole faces (z = 0). Axial sensors S1-S4 at r = 0.62 m on the axes, between the
      # supporting pairs; radial sensors S5 (x), S6 (y) at r = 0.70 m, 40 mm below B.
      sensors:
        names: ["S1", "S2", "S3", "S4", "S5", "S6"]
        position_x_m: [0.62, 0.0, -0.62, 0.0, 0.70, 0.0]
        position_y_m: [0.0, 0.62, 0.0, -0.62, 0.0, 0.70]
        position_z_m: [0.0, 0.0, 0.0, 0.0, -0.04, -0.04]
        direction_x: [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]   # unit direction vectors (dimensionless)
        direction_y: [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        direction_z: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        offset_m: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]   # assumption: calibrated
        noise_std_m: 5.0e-7          # assumption: 0.5 um RMS
        quantisation_m: 1.0e-7       # assumption: 0.1 um steps
        velocity_filter_s: 0.0005    # assumption: one sample period
      # Supporting pairs M1-M8 at r = 0.60 m, angles 22.5 + 45 k deg, force along +z.
      # Centering pairs M9 (+x), M10 (+y) at r = 0.30 m, 60 mm below B.
      actuators:
        names: ["M1", "M2", "M3", "M4", "M5", "M6", "M7", "M8", "M9", "M10"]
        position_x_m: [0.554328, 0.22961, -0.22961, -0.554328, -0.554328, -0.22961, 0.22961, 0.554328, 0.30, 0.0]
        position_y_m: [0.22961, 0.554328, 0.554328, 0.22961, -0.22961, -0.554328, -0.554328, -0.22961, 0.0, 0.30]
        position_z_m: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.06, -0.06]
        direction_x: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]   # unit direction vectors (dimensionless)
        direction_y: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
        direction_z: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]
        # Force law (8), derived with amb_model.force_law.fit_force_law (python -m
        # amb_model.derivation): supporting pairs from Table 1 per pair (k_i = 530/8 N/A,
        # k_s = 110.6e6/8 N/m, weight 1867 kg * 9.81 / 8 carried at zero current, x1^b = 0.595 mm)
        # with the assumption k2 = d_min = 0.5 mm -> k1 = 1.28849 mm, H0 = 161.6896 A,
        # a = 7.032107e-8 N m^2/A^2. Centering pairs (assumption): k_i = 250 N/A,
        # k_s = 25e6 N/m, symmetric at d_op = 0.4 mm, k2 = 0.4 mm -> k1 = 1.2 mm, H0 = 80 A,
        # a = 5e-7 N m^2/A^2.
        force_law_a: [7.032107e-08, 7.032107e-08, 7.032107e-08, 7.032107e-08, 7.032107e-08, 7.032107e-08, 7.032107e-08, 7.032107e-08, 5.0e-07, 5.0e-07]   # N m^2/A^2
        force_law_h0_a: [161.6896, 161.6896, 161.6896, 161.6896, 161.6896, 161.6896, 161.6896, 161.6896, 80.0, 80.0]
        force_law_k1_m: [0.00128849, 0.00128849, 0.00128849, 0.00128849, 0.00128849, 0.00128849, 0.00128849, 0.00128849, 0.0012, 0.0012]
        force_law_k2_m: [0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0005, 0.0004, 0.0004]
        operating_point_m: [0.000595, 0.000595, 0.000595, 0.000595, 0.000595, 0.000595, 0.000595, 0.000595, 0.0004, 0.0004]   # paper: x1^b = 0.595 mm (supporting)
        # Safety bearings (assumption): 0.1 mm clearance either side of d_op; lift-off from the
        # lower bearing with +1000 kg (centred) then needs at most 48.3 A in one supporting coil
        # (69 % of 70 A; the rotor's own r_BC tilts the load towards M4-M7).
        safety_lower_m: [0.000495, 0.000495, 0.000495, 0.000495, 0.000495, 0.000495, 0.000495, 0.000495, 0.0003, 0.0003]
        safety_upper_m: [0.000695, 0.000695, 0.000695, 0.000695, 0.000695, 0.000695, 0.000695, 0.000695, 0.0005, 0.0005]
        current_limit_a: [70.0, 70.0, 70.0, 70.0, 70.0, 70.0, 70.0, 70.0, 30.0, 30.0]   # assumption
        current_loop_tf_s: [0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.00022, 0.0003, 0.0003]   # paper: T_f = 0.22 ms; centering 0.3 ms assumption
      contact:
        stiffness_n_per_m: 2.0e+11   # assumption: per contact (pair and side)
        damping_n_s_per_m: 1.0e+07   # assumption: damping ratio ~0.7 for 1867/8 kg

"""amb_analysis: what the table does, measured and drawn.

- :mod:`amb_analysis.frf`: frequency-response estimators (periodic multisine, Welch H1),
  sensitivity peak and its ISO 14839-3 zone (pure numpy/scipy);
- :mod:`amb_analysis.offline`: excitation of the offline closed loop of the cores (reference,
  disturbance force, injection at the controller input): closed-loop matrix, compliance and
  sensitivity per axis;
- :mod:`amb_plant_sim.drilling`: a small drilling force model (Fig. 14);
- :mod:`amb_analysis.figures`: the simulated analogues of the paper's figures (`amb figures`);
- :mod:`amb_analysis.recording`: MCAP recording of a running graph and reading it back;
- :mod:`amb_analysis.plot`: the usual figures of a recording (`amb plot`);
- :mod:`amb_analysis.graph`: the same measurements against a running node graph (rclpy);
- :mod:`amb_analysis.cli`: the `figures`, `plot` and `probe` subcommands of `amb`.
"""

"""Studies: what drives many runs and reads measured data; nothing in the step knows about it.

- :mod:`~fempic.study.runner`: one run, many side by side, reuse of runs already made;
- :mod:`~fempic.study.sweep`: `fempic sweep` and `fempic sensitivity` (the paper's Figs 7-10);
- :mod:`~fempic.study.calibration`: `fempic calibrate` (root-find the outlet to a measured m_dot);
- :mod:`~fempic.study.effects`: the effects a simulation can differ from the rig by, by name;
- :mod:`~fempic.study.diagnosis`: `fempic synthesize`, `compare`, `diagnose`;
- :mod:`~fempic.study.demo`: the demos' shared options and the paper's numbers.
"""

"""The experimenter: experiments (6.1, 7.1.3), ``simulate``, scenarios, report and bench.

The only code that imports both halves: the simulated world (:mod:`sim.world`,
:mod:`sim.devices`) to measure, and the calibration library (:mod:`calib`) to plan poses
with the nominal model and to calibrate.
"""

"""The MuJoCo test bench.

* :mod:`sim.devices` — measuring devices behind one interface (tracker, ideal PZ, OCT);
* :mod:`sim.world` — the true world: world file, MjSpec, statics, the simulator;
* :mod:`sim.studies` — the experimenter: experiments, ``simulate``, scenarios, report, bench.

Layers: ``calib`` < ``sim.devices`` < ``sim.world`` < ``sim.studies``; only the studies
import calib's solvers.
"""

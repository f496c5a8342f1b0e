"""Simulated measuring devices behind one interface (:class:`Device`)."""

from sim.devices.base import Device, Reading, SiteView
from sim.devices.ideal_pz import IdealPZ
from sim.devices.tracker import Tracker

__all__ = ["Device", "IdealPZ", "Reading", "SiteView", "Tracker"]

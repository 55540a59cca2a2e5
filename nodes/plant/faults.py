"""The plant's faults and their targets: the engine's part of the rig's fault catalogue.

The plant (:mod:`nodes.plant.insertion`) inserts these faults on its actuators, sensors and
LVDT wires; the bench learns them through the profile (:data:`nodes.profile.PROFILE`,
``plant_faults`` and ``plant_targets``) and adds its own node and bus faults
(:func:`rig.faults.catalogue`).

>>> from rig.faults import FaultCatalogue
>>> cat = FaultCatalogue(PLANT_FAULTS, PLANT_TARGETS)
>>> cat.request("loe", "a8", value=0.4, duration_ms=2000).describe()
'loe on a8: value=0.4, for 2000 ms'
>>> [t.name for t in cat.targets("actuator")]
['wf', 'a8', 'a125']
"""

from __future__ import annotations

from rig.faults.catalogue import BURST_MAX_MS, BURST_MIN_MS, FaultSpec, Target, param

#: The faults the plant inserts (owner ``plant``), by TEST_CMD on its bus.
PLANT_FAULTS = (
    # actuator faults: the piston (lock, hardover, stuck) or what the engine sees of it (loe, drift)
    FaultSpec("loe", 1, "plant", ("actuator",),
              "loss of effectiveness: the engine sees f times the actuator's deviation from design (B F u)",
              (param("value", "effectiveness f", "", 0.0, 1.0, required=True),)),
    FaultSpec("lock", 2, "plant", ("actuator",),
              "lock-in-place: the piston holds its position at onset; the drive current has no effect"),
    FaultSpec("hardover", 3, "plant", ("actuator",),
              "hard-over: the servo valve opens fully and the piston runs at its rate limit to a stop",
              (param("value", "direction: +1 max stop, -1 min stop", "", choices=(-1.0, 1.0), default=1.0),)),
    FaultSpec("stuck", 4, "plant", ("actuator",),
              "stuck at a position: the piston runs at its rate limit to the position and stays there",
              (param("value", "position", "{unit}", scale="target", required=True),)),
    FaultSpec("drift", 5, "plant", ("actuator",),
              "slow drift: what the engine sees creeps away from the piston (linkage), value per second",
              (param("value", "drift rate", "{unit}/s", -0.1, 0.1, scale="span", required=True),)),
    # sensor faults, on the measured quantity or on the ADC input
    FaultSpec("bias", 8, "plant", ("sensor", "lvdt"), "bias: a constant offset of the measured quantity",
              (param("value", "offset", "{unit}", -1.0, 1.0, scale="span", required=True),)),
    FaultSpec("drift", 9, "plant", ("sensor", "lvdt"), "drift: an offset growing from the fault's start",
              (param("value", "drift rate", "{unit}/s", -0.1, 0.1, scale="span", required=True),)),
    FaultSpec("stuck", 10, "plant", ("sensor", "lvdt"),
              "stuck: the sensor output freezes at its value at onset, or at the given value (wire noise stays)",
              (param("value", "stuck value (default: the value at onset)", "{unit}", scale="target"),)),
    FaultSpec("noise", 11, "plant", ("sensor", "lvdt"), "extra noise: Gaussian noise on the measured quantity",
              (param("value", "standard deviation", "{unit}", 0.0, 0.1, scale="span", required=True),)),
    FaultSpec("open", 12, "plant", ("sensor", "lvdt"), "open circuit: the ADC input floats to its rail (full scale)"),
    FaultSpec("short", 13, "plant", ("sensor", "lvdt"), "short to ground: the ADC input reads 0 V"),
    FaultSpec("intermittent", 14, "plant", ("sensor", "lvdt"),
              "intermittent contact: the line opens (ADC rail) in random bursts",
              (param("value", "longest burst", "ms", BURST_MIN_MS, BURST_MAX_MS, default=200.0),
               param("value2", "shortest burst", "ms", BURST_MIN_MS, BURST_MAX_MS, default=BURST_MIN_MS))),
    # wire faults
    FaultSpec("open_sec_a", 15, "plant", ("lvdt",), "open LVDT secondary A: its demodulated amplitude drops to 0 V"),
    FaultSpec("open_sec_b", 16, "plant", ("lvdt",), "open LVDT secondary B: its demodulated amplitude drops to 0 V"),
)

#: The plant's fault targets: actuators (16..), sensors and LVDTs (32..).
PLANT_TARGETS = (
    Target("wf", 16, "actuator", "kg/s", 0.0, 3.27675, "fuel metering valve (fuel flow)"),
    Target("a8", 17, "actuator", "m2", 0.0, 0.13107, "nozzle throat area actuator"),
    Target("a125", 18, "actuator", "m2", 0.0, 0.0327675, "front VABI area actuator"),
    Target("nh", 32, "sensor", "%", 0.0, 131.07, "high-pressure spool speed pickup"),
    Target("tc", 33, "sensor", "K", 273.15, 1645.15, "gas temperature thermocouple (type K)"),
    Target("p_hi", 34, "sensor", "kPa", 0.0, 2047.5, "turbine inlet pressure transducer"),
    Target("p_lo", 35, "sensor", "kPa", 0.0, 2047.5, "turbine outlet pressure transducer"),
    Target("lvdt_wf", 36, "lvdt", "mm", -100.0, 100.0, "LVDT of the fuel metering valve"),
    Target("lvdt_a8", 37, "lvdt", "mm", -100.0, 100.0, "LVDT of the A8 actuator"),
    Target("lvdt_a125", 38, "lvdt", "mm", -100.0, 100.0, "LVDT of the A125 actuator"),
)

__all__ = ["PLANT_FAULTS", "PLANT_TARGETS"]

"""vce-hil-rig: a software hardware-in-the-loop rig for distributed engine control over CAN."""

__version__ = "0.1.0"

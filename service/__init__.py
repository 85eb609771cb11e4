"""Onboard rollover warning service for heavy vehicles.

The package holds what runs on the truck's CAN gateway: the vehicle model,
CAN I/O, estimation, warnings, the drive log and log analysis.
"""

__version__ = "0.1.0"

"""The process hosts: the controller and the plant emulator as bench processes (``python -m bench.hosts.*``).

They wrap the core models (controller/, plantsim/) with the bench runtime (configuration, records,
telemetry, the node main loop); the cores import nothing from here.
"""

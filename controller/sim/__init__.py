"""The simulated LIMPACT: hydraulic motors, sensors, the simulated backend, the offline runner.

Public to the server: nothing directly (dry-runs go through ``controller.protocols.dryrun``).
The real-time process never imports this package; the command line hands it a backend.
"""

"""Offline design and the paper's experiments: identification, the motor bench, torque-loop design.

Public to the server: nothing. Runs offline (``limpact sim ...``), never in the real-time process.
"""

"""The 1 kHz control core: tick, torque loop, safety layer, station and the rigid-body model.

Public to the server: ``safety`` (limits, trip names, states) and ``station.CHANNELS``; the rest is
the real-time path. Nothing here imports the runtime, the simulator, the hardware or the link.
"""

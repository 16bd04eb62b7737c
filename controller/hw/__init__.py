"""The NI-DAQ hardware backend and the channel map and calibration of a station (TOML).

Public to the server: nothing; ``limpact controller --backend daq`` builds the backend from here.
"""

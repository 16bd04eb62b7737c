"""The station as the server sees it: the monitor of the live controller and its supervisor.

Imports only the controller's link and safety facts; nothing of the API, the trials or the exports.
"""

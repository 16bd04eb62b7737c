"""The real-time controller process: the runtime, loop pacing and the shared-memory link.

Public to the server: ``link`` (``LinkClient``, the segment layout and its errors) only.
"""

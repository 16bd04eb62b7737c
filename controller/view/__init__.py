"""The 3D view of a station: a viser server in its own process (``limpact view``).

It attaches read-only to the station's shared-memory link (``controller.rt.link.LinkClient``:
``newest()`` and the heartbeat, never a command or a program) or plays a trial's recording, and
draws the exoskeleton, the patient's arm, the reference pose, the ranges of motion, the joint
torques and the safety state. docs/viewer.md describes the process, its loopback-only port and
the server's authenticated proxy.

    controller/view/config.py    the scene file (scene.json) the server writes, and its defaults
    controller/view/sources.py   where the poses come from: the live link or a recording
    controller/view/scene.py     the viser scene and its per-frame update
    controller/view/app.py       the process: arguments, the 60 Hz loop
"""

"""MAVLink adapter: transport (``connection``) -> protocol (``messages``, ``profiles``, ``frames``, ``clock``)
-> ``commander`` (the onboard process's client). ENU/FLU inside the project; NED/FRD only in ``frames``."""

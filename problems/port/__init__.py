"""The port example: its deterministic generator (:mod:`.generator`). The files it writes ship
with the package, in ``clfgmr/data`` (:func:`clfgmr.data.example_path`)."""

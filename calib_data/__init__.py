"""Packaged rig calibrations (``default_rig.json``), in the format ``asmcheck calibrate`` writes."""

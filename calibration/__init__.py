"""Cell calibration: F/T sensor bias and tool gravity, tool-tip offset, workpiece frame.

Profiles (TOML, validated, content-hashed) hold the results; see ``calibration/README.md``.

    from calibration.profile import load_profile
    from calibration.ft import identify_ft, compensate, to_process_forces
    from calibration.tool import fit_tool_offset, tilt_rotation
    from calibration.frame import workpiece_frame, apply_transform
"""

"""The one import of `mujoco.mjx` (a leaf module, so the simulator's engine can use it without
importing the `kdto.detumble` package)."""


def quiet_mjx_import():
    """`mujoco.mjx`, imported with its two 'Failed to import warp' lines kept out of our output
    (kdto's one MJX import: `kdto.detumble.sim.engine.load_mjx` and the CLI use it)."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        from mujoco import mjx
    return mjx

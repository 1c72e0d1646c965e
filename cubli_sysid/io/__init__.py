"""Input and output at the edges: atomic file writing, HDF5 and MCAP readers and writers."""

__all__ = ["atomic_output", "check_input_file", "check_output_path", "data_path"]


def __getattr__(name: str):  # noqa: ANN202
    """The names of :data:`__all__` from :mod:`cubli_sysid.io.files`, imported on first use
    (importing one reader, or ``--version``, does not load hashing and TOML parsing)."""
    if name in __all__:
        from cubli_sysid.io import files

        return getattr(files, name)
    raise AttributeError(f"module 'cubli_sysid.io' has no attribute {name!r}")

"""Input and output at the edges: atomic file writing, HDF5 and MCAP readers and writers."""

from cubli_sysid.io.files import atomic_output, check_input_file, check_output_path, data_path

__all__ = ["atomic_output", "check_input_file", "check_output_path", "data_path"]

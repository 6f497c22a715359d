"""Compile a small C++ probe program against twin's header-only kernels (tests only).

``twin/dp5_core.hpp`` and ``twin/fast_tanh.hpp`` are checked by compiling a program that
includes them with the project's compiler (``twin.native._compiler``) and reading its output.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from twin import native


def compile_probe(program: str, directory: Path, name: str = "probe") -> Path:
    """Write ``program`` to ``directory/name.cpp``, compile it (-O2, C++17, twin's headers on
    the include path) and return the executable's path."""
    source = directory / f"{name}.cpp"
    source.write_text(program)
    binary = directory / name
    header_dir = native.HEADERS[0].parent
    command = [*native._compiler(), "-O2", "-std=c++17", f"-I{header_dir}", str(source)]
    subprocess.run([*command, "-o", str(binary)], check=True, capture_output=True)
    return binary

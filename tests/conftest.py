"""Shared fixtures: the FMUs are built once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Both FMUs (``"controller"``, ``"plant"``), built once per session into a temp folder."""
    from fmu_src.export import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="session")
def native_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Both FMUs of the native build (no Python inside), built once per session; skipped without a C compiler."""
    from fmu_src.export.native_build import build_native_fmus
    from fmu_src.mpc.kernels import find_c_compiler

    if find_c_compiler() is None:
        pytest.skip("no C compiler (cc, gcc or clang on PATH, or $CC)")
    return build_native_fmus(tmp_path_factory.mktemp("native_fmus"), ("controller", "plant"))

"""`gyrojax._xla_flags`: the XLA:CPU flags importing gyrojax adds to `XLA_FLAGS`.

Oracle: the flags string itself (what XLA parses when its backend starts), for a caller
with no flags, with other flags, with a value of their own, and opting out.
"""

from __future__ import annotations

import os

from gyrojax import _xla_flags
from gyrojax._xla_flags import CPU_FLAGS, apply_cpu_flags


def test_flags_are_added_to_the_callers_flags():
    env = {}
    assert apply_cpu_flags(env) == " ".join(CPU_FLAGS)
    assert env["XLA_FLAGS"] == " ".join(CPU_FLAGS)
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    apply_cpu_flags(env)
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=4", *CPU_FLAGS]
    apply_cpu_flags(env)  # applied twice: nothing repeated
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=4", *CPU_FLAGS]


def test_a_flag_the_caller_names_keeps_its_value():
    name = CPU_FLAGS[0].split("=")[0]
    env = {"XLA_FLAGS": f"{name}=true"}
    apply_cpu_flags(env)
    assert env["XLA_FLAGS"] == f"{name}=true"


def test_opting_out_and_an_unknown_jaxlib_add_nothing(monkeypatch):
    env = {"GYROJAX_XLA_FLAGS": "0"}
    assert apply_cpu_flags(env) == ""
    assert "XLA_FLAGS" not in env
    monkeypatch.setattr(_xla_flags, "JAXLIB_SERIES", "999.")
    env = {}
    apply_cpu_flags(env)
    assert "XLA_FLAGS" not in env


def test_importing_gyrojax_set_them_in_this_process():
    # conftest imports gyrojax before JAX computes anything (the backend reads them then).
    assert set(CPU_FLAGS) <= set(os.environ["XLA_FLAGS"].split())

"""The bring-up's capability and status bits are sfa_proto's: ``softforce.bringup`` takes them
from ``softforce._core``, whose tables match ``crates/sfa_proto/src/lib.rs`` (``capability``,
``device_flags``) bit for bit."""

import re
from pathlib import Path

import pytest

from softforce import _core, bringup

PROTO = Path(__file__).resolve().parent.parent / "crates" / "sfa_proto" / "src" / "lib.rs"


def _constants(module: str) -> dict[str, int]:
    """``pub const NAME: uN = 1 << k;`` of ``pub mod module`` in sfa_proto."""
    text = PROTO.read_text()
    body = re.search(rf"pub mod {module} \{{(.*?)\n\}}", text, re.S)
    assert body, f"no `pub mod {module}` in {PROTO}"
    found = re.findall(r"pub const (\w+): u\d+ = 1 << (\d+);", body.group(1))
    return {name: 1 << int(shift) for name, shift in found}


@pytest.mark.parametrize(
    ("module", "table"),
    [("capability", _core.CAPABILITY_BITS), ("device_flags", _core.DEVICE_FLAG_BITS)],
)
def test_the_cores_tables_are_sfa_protos(module, table):
    assert dict(table) == _constants(module)


@pytest.mark.parametrize(
    "name", ["HOST_CLOCKED", "RESERVOIR_VALVE", "HOME_SWITCH", "AT_HOME", "VALVE_OPEN"]
)
def test_the_bringup_bits_are_the_cores(name):
    cores = dict(_core.CAPABILITY_BITS) | dict(_core.DEVICE_FLAG_BITS)
    assert getattr(bringup, name) == cores[name]

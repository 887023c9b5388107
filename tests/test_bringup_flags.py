"""The bring-up's capability and status bits are sfa_proto's: ``softforce._core`` does not
export them, so ``softforce.bringup.device`` writes them once and this holds them to
``crates/sfa_proto/src/lib.rs`` (``capability``, ``device_flags``)."""

import re
from pathlib import Path

import pytest

from softforce import bringup

PROTO = Path(__file__).resolve().parent.parent / "crates" / "sfa_proto" / "src" / "lib.rs"


def _constants(module: str) -> dict[str, int]:
    """``pub const NAME: uN = 1 << k;`` of ``pub mod module`` in sfa_proto."""
    text = PROTO.read_text()
    body = re.search(rf"pub mod {module} \{{(.*?)\n\}}", text, re.S)
    assert body, f"no `pub mod {module}` in {PROTO}"
    found = re.findall(r"pub const (\w+): u\d+ = 1 << (\d+);", body.group(1))
    return {name: 1 << int(shift) for name, shift in found}


@pytest.mark.parametrize(
    ("module", "names"),
    [
        ("capability", ["HOST_CLOCKED", "RESERVOIR_VALVE", "HOME_SWITCH"]),
        ("device_flags", ["AT_HOME", "VALVE_OPEN"]),
    ],
)
def test_the_bits_are_sfa_protos(module, names):
    proto = _constants(module)
    assert {n: getattr(bringup, n) for n in names} == {n: proto[n] for n in names}

"""The ECU simulator's fault-injection specs (--mute, --xcp-mute): parsed in the library, refused with the
option named."""

from __future__ import annotations

import pytest

from railcal.errors import ConfigError
from railcal.sim.ecu import parse_mutes, parse_xcp_mute


def test_mutes_parse_to_cycle_windows():
    assert parse_mutes(["ECU_Lambda@300-340", "ECU_Engine@0-0"]) == {"ECU_Lambda": (300, 340), "ECU_Engine": (0, 0)}
    assert parse_mutes(None) == {}


@pytest.mark.parametrize("bad", ["garbage", "ECU_Engine@a-b", "@1-2", "ECU_Engine@5-2", "ECU_Engine@-1-2", "A@1-2@3"])
def test_bad_mutes_name_the_option(bad):
    with pytest.raises(ConfigError, match="--mute"):
        parse_mutes([bad])


def test_xcp_mute():
    assert parse_xcp_mute("400:2") == (400, 2.0)
    assert parse_xcp_mute(None) is None
    for bad in ("400", "x:2", "400:-1", "-3:1", "400:nan", "400:inf"):
        with pytest.raises(ConfigError, match="--xcp-mute"):
            parse_xcp_mute(bad)

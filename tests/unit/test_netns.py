"""The pieces of cdp_tools.netns that need no root: the loss filter, the forwarder's
checksum rewrite and reading an env node's published count."""
import struct

import pytest

from cdp_tools.netns import episodes_published, loss_filter, without_udp_checksum


def test_loss_filter_matches_the_asked_share_of_the_random_range():
    program = loss_filter(0.05).split(",")
    assert program[0] == "4"  # four instructions
    load, compare = program[1].split(), program[2].split()
    assert load == ["32", "0", "0", str(2**32 - 4096 + 56)]  # ld rand
    assert compare[0] == "53" and int(compare[3]) == int(0.05 * 2**32)  # jge threshold
    assert loss_filter(0.0).split(",")[2].split()[3] == "0"  # never below 0: no loss
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError):
            loss_filter(bad)


def frame(protocol=17, fragment_offset=0, checksum=0xBEEF):
    ethernet = b"\x02" * 6 + b"\x04" * 6 + b"\x08\x00"
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 28 + 4, 1, fragment_offset, 64, protocol, 0,
                     b"\x0a\x00\x00\x01", b"\x0a\x00\x00\x02")
    udp = struct.pack("!HHHH", 7400, 7411, 12, checksum)
    return ethernet + ip + udp + b"data"


def test_the_udp_checksum_is_cleared_only_where_a_udp_header_is():
    out = without_udp_checksum(frame())
    assert out[:40] == frame()[:40] and out[40:42] == b"\x00\x00" and out[42:] == b"data"
    assert len(out) == len(frame())
    for untouched in (frame(protocol=6), frame(fragment_offset=185), frame()[:30]):
        assert without_udp_checksum(untouched) == untouched


def test_episodes_published_is_read_from_a_diagnostics_echo():
    echo = ("header:\n  stamp:\n    sec: 1\nstatus:\n- level: 0\n  name: env_node_0\n  values:\n"
            "  - key: episodes_sent\n    value: '7'\n  - key: episodes_published\n"
            "    value: '1234'\n---\n")
    assert episodes_published(echo) == 1234
    assert episodes_published(echo.replace("episodes_published", "episodes_resent")) is None
    assert episodes_published("") is None

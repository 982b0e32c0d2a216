"""Vehicle ids and MAVLink networks (planner/mission/ids.py): the mapping and its limits."""

from __future__ import annotations

import pytest

from columba.planner.mission import ids


def test_one_network_is_what_it_always_was():
    for vid in (1, 17, 254):
        assert ids.split(vid) == (0, vid)
        assert ids.label(vid, 254) == str(vid)
        assert ids.port(14540, vid) == 14540 + vid - 1
    assert ids.networks(254) == 1 and ids.networks(1) == 1


def test_vids_past_254_are_further_networks_and_round_trip():
    assert ids.split(255) == (1, 1) and ids.split(508) == (1, 254) and ids.split(509) == (2, 1)
    assert ids.label(272, 1000) == "1:18" and ids.label(17, 1000) == "0:17"
    assert ids.networks(1000) == 4 and list(ids.network_vids(3, 1000)) == list(range(763, 1001))
    assert ids.port(14540, 300) == 14540 + 1000 + 45 and ids.network_port(14550, 3) == 17550
    seen = set()
    for vid in range(1, ids.MAX_VID + 1):
        n, s = ids.split(vid)
        assert 1 <= s <= ids.NETWORK_SIZE and ids.join(n, s) == vid
        seen.add((n, s))
    assert len(seen) == ids.MAX_VID
    # the default port layout of every network stays a UDP port
    assert ids.port(14540, ids.MAX_VID) <= 65535 and ids.network_port(14550, ids.MAX_NETWORKS - 1) <= 65535


def test_a_small_network_size_for_tests():
    assert [ids.split(v, 3) for v in (1, 3, 4, 6, 7)] == [(0, 1), (0, 3), (1, 1), (1, 3), (2, 1)]
    assert ids.label(4, 6, 3) == "1:1" and ids.label(3, 3, 3) == "3"
    assert list(ids.network_vids(1, 5, 3)) == [4, 5] and not ids.network_vids(2, 6, 3)


@pytest.mark.parametrize("call, field", [
    (lambda: ids.split(0), "vehicle id"),
    (lambda: ids.join(0, 255), "sysid"),
    (lambda: ids.join(1, 4, 3), "sysid"),
    (lambda: ids.join(-1, 1), "network"),
    (lambda: ids.split(1, 255), "network_size"),
    (lambda: ids.split(1, 0), "network_size"),
])
def test_bad_ids_are_refused_naming_the_field(call, field):
    with pytest.raises(ValueError, match=field):
        call()

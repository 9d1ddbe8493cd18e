"""The discrete-event model of bench/relay.py (bench/relay_sim.py): what it must get right for
its curves to mean anything."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "bench"))
import relay_sim  # noqa: E402

SIZES = [10_000 + 500 * i for i in range(20)]


@pytest.mark.parametrize("relays", [0, 1, 4])
def test_links_always_up_every_chunk_crosses_every_hop_once(relays):
    r = relay_sim.simulate(SIZES, relay_sim.chain_links(relays), 0, relays + 1, relays + 2, 0.0, seed=0)
    assert r.delivered_s is not None
    assert all(v == sum(SIZES) for v in r.link_payload.values())
    assert all(abs(x - 1 / 0.85) < 1e-9 for x in r.hop_ratio().values())  # only the goodput overhead
    # Pipelined: one hop's time plus one chunk per further hop, plus the reconnect-free start.
    one_hop = sum(SIZES) / (500_000 * 0.85)
    assert one_hop <= r.delivered_s <= one_hop + relays * max(SIZES) / (500_000 * 0.85) + 1e-9


def test_store_and_forward_delivers_where_routers_alone_do_not():
    links = relay_sim.chain_links(6)
    sf = [relay_sim.simulate(SIZES, links, 0, 7, 8, 0.7, seed=s, horizon_s=3000).delivered_s for s in range(10)]
    ro = [
        relay_sim.simulate(SIZES, links, 0, 7, 8, 0.7, seed=s, horizon_s=3000, store_and_forward=False).delivered_s
        for s in range(10)
    ]
    assert all(t is not None for t in sf)
    assert sum(t is None for t in ro) >= 5  # a 7-hop path up at once is rare at 70 % down


def test_a_cut_transfer_costs_bytes_but_not_the_chunk():
    r = relay_sim.simulate(SIZES, relay_sim.chain_links(2), 0, 3, 4, 0.5, seed=3, cycle_s=2.0)
    assert r.delivered_s is not None
    assert all(v == sum(SIZES) for v in r.link_payload.values())
    assert max(r.hop_ratio().values()) > 1 / 0.85  # some transfers were cut and sent again


def test_mesh_is_connected_end_to_end():
    links = relay_sim.random_mesh(12, seed=4)
    r = relay_sim.simulate(SIZES, links, 0, 11, 12, 0.0, seed=0)
    assert r.delivered_s is not None

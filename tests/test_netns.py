"""The live system across two hosts: simulator and policy in two network namespaces joined by a veth
pair, over UDP only (benchmarks/netns.py), give the pure core's R.

Skipped, with the reason, where network namespaces cannot be made (not root, no iproute2). The
traffic stays between the two namespaces: each holds only its loopback and its end of the link,
with no default route. One episode each, bounded by timeouts; the namespaces are removed afterwards.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from live import live_env, policy_process, run_sim  # noqa: E402
from netns import namespaces, netns_unavailable, veth_link  # noqa: E402
from ros_helpers import private_domain  # noqa: E402

from aus_policy.policy import play  # noqa: E402
from aus_policy.registry import make_policy  # noqa: E402
from aus_sim.episode import Episode, EpisodeSpec  # noqa: E402
from aus_sim.topology import generate  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def can_make_namespaces():
    why = netns_unavailable()
    if why:
        pytest.skip(f"two network namespaces are needed: {why}")


def core_R(nodes: int, horizon: int, seed: int) -> float:
    """Greedy's R on the episode of `seed` (MA at 50 %) in the pure core, one process, no ROS."""
    spec = EpisodeSpec(generate(nodes, seed), "MA", 0.5, seed, horizon)
    return play(make_policy("greedy", seed=seed), Episode(spec)).result().R


@pytest.mark.parametrize(
    "discovery, nodes, horizon",
    [("multicast", 185, 50), ("static", 60, 15)],  # the paper's swarm, and a small one with multicast blocked
)
def test_an_episode_across_a_veth_link_gives_the_core_R(can_make_namespaces, discovery, nodes, horizon, tmp_path):
    seed = 1_000_000
    base = live_env(private_domain(), tmp_path / "ros_log")
    with veth_link(discovery) as link:
        names = set(link.namespace.values())
        for side in ("sim", "policy"):  # nothing but the loopback and the link, and no way out of it
            addresses = link.addresses(side)
            assert set(addresses) == {"lo", link.device[side]} and link.address[side] in addresses[link.device[side]]
            assert "default" not in link.routes(side)
            assert ("224.0.0.0/4" in link.routes(side)) == (discovery == "multicast")
        sim_args = ["--mode", "lockstep", "--nodes", str(nodes), "--horizon", str(horizon), "--seed", str(seed),
                    "--scenario", "MA", "--damage", "0.5", "--episodes", "1", "--start-timeout", "60"]  # fmt: skip
        policy_err, sim_err = tmp_path / "policy.err", tmp_path / "sim.err"
        with policy_process("greedy", link.env("policy", base), policy_err, 10, prefix=link.prefix("policy")):
            [row] = run_sim(sim_args, link.env("sim", base), sim_err, timeout=180, policy_err=policy_err,
                            prefix=link.prefix("sim"))  # fmt: skip
        sent = {side: link.bytes_sent(side) for side in ("sim", "policy")}
    assert row["R"] == core_R(nodes, horizon, seed)
    assert row["steps"] == horizon and row["actions_missed"] == 0 and row["actions_applied"] > 0, row
    assert row["latency_p50_ms"] > 0, row
    # the graphs went one way over the link and the answers the other (not through shared memory)
    assert sent["sim"] > horizon * 1000 and sent["policy"] > horizon * 100, sent
    assert not names & set(namespaces())  # removed

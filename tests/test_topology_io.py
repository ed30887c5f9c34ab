"""Topology files (JSON, GraphML, networkx): round trips, every refusal, and `aus-topology`."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from aus_sim import topology_io
from aus_sim.cli import topology_main
from aus_sim.swarm import SwarmState
from aus_sim.topology import demo, generate
from aus_sim.topology_io import SLOT_ATTRS, SLOT_KEYS, TopologyError

ARRAYS = ("node_type", "node_state", "capacity", "src", "dst", "edge_type")


def assert_same(a, b):
    assert a.names == b.names
    for name in ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert getattr(a, name).dtype == getattr(b, name).dtype, name


@pytest.fixture(scope="module")
def net():
    return generate(185, seed=4)


# ----- round trips -------------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".json", ".graphml"])
def test_file_round_trip_is_lossless(net, tmp_path, suffix):
    path = tmp_path / f"swarm{suffix}"
    topology_io.save(net, path)
    back = topology_io.load(path)
    assert_same(net, back)
    assert back.meta == net.meta


def test_networkx_round_trip_is_lossless(net):
    graph = topology_io.to_networkx(net)
    assert graph.nodes["S0"]["type"] == "S" and graph.nodes["S0"]["state"] == "active"
    assert set(SLOT_ATTRS) <= set(graph.nodes["S0"])
    assert {graph.edges[e]["type"] for e in graph.edges} == set(net.edges_by_type())
    back = topology_io.from_networkx(graph)
    assert_same(net, back)
    assert back.meta == net.meta


def test_graphml_is_readable_by_networkx(net, tmp_path):
    topology_io.save_graphml(net, tmp_path / "g.graphml")
    assert_same(net, topology_io.from_networkx(nx.read_graphml(tmp_path / "g.graphml")))


@pytest.mark.parametrize("suffix", [".json", ".graphml"])
def test_missing_capacity_is_derived_like_the_generator(net, tmp_path, suffix):
    graph = topology_io.to_networkx(net)
    for _, attrs in graph.nodes(data=True):
        for key in SLOT_ATTRS:
            del attrs[key]
    if suffix == ".json":
        doc = {
            "format": "aus-topology",
            "version": 1,
            "nodes": [{"id": n, **a} for n, a in graph.nodes(data=True)],
            "edges": [{"src": s, "dst": d} for s, d in graph.edges],
        }
        (tmp_path / "u.json").write_text(json.dumps(doc))
    else:
        graph.graph["meta"] = "{}"
        nx.write_graphml(graph, tmp_path / "u.graphml")
    back = topology_io.load(tmp_path / f"u{suffix}")
    assert_same(net, back)


def test_demo_file_summary_matches(tmp_path):
    topology_io.save(demo(), tmp_path / "demo.json")
    back = topology_io.load(tmp_path / "demo.json")
    assert (back.n_nodes, back.n_edges) == (185, 399)
    assert SwarmState(back).performance() == SwarmState(demo()).performance()


# ----- JSON refusals -----------------------------------------------------------------
BASE = {
    "format": "aus-topology",
    "version": 1,
    "nodes": [
        {"id": "T0", "type": "T"},
        {"id": "S0", "type": "S", "state": "active"},
        {"id": "S1", "type": "S"},
        {"id": "D0", "type": "D"},
        {"id": "I0", "type": "I"},
        {"id": "S2", "type": "S", "state": "standby"},
    ],
    "edges": [
        {"src": "T0", "dst": "S0", "type": "T->S"},
        {"src": "S0", "dst": "D0"},
        {"src": "D0", "dst": "I0"},
        {"src": "I0", "dst": "T0"},
        {"src": "S0", "dst": "S1"},
        {"src": "T0", "dst": "S1"},
        {"src": "S1", "dst": "D0"},
    ],
}
FULL = {key: 9 for key in SLOT_KEYS}


def write(tmp_path, doc, name="swarm.json"):
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc, indent=1))
    return path


def refusal(path):
    with pytest.raises(TopologyError) as info:
        topology_io.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    return message


def test_base_document_loads(tmp_path):
    topology = topology_io.load(write(tmp_path, BASE))
    assert topology.names == ("T0", "S0", "S1", "D0", "I0", "S2")
    assert topology.n_edges == 7 and SwarmState(topology).performance() == 2
    assert topology.capacity[5].tolist() == np.ceil(np.median(topology.capacity[[1, 2]], axis=0)).tolist()


def node(i, **fields):
    return lambda doc: doc["nodes"][i].update(fields)


def edge(i, **fields):
    return lambda doc: doc["edges"][i].update(fields)


def add(key, item):
    return lambda doc: doc[key].append(item)


def drop(key, i=None, field=None):
    return lambda doc: doc.pop(key) if i is None else doc[key][i].pop(field)


JSON_REFUSALS = {
    "unknown node type": (node(1, type="X"), ['nodes[1] (id "S0")', "unknown type 'X'"]),
    "unknown state": (node(1, state="broken"), ['nodes[1] (id "S0")', "unknown state 'broken'"]),
    "edge type not in SPEC": (
        add("edges", {"src": "S0", "dst": "T0"}),
        ['edges[7] ("S0" -> "T0")', "no S->T edge type"],
    ),
    "declared type contradicts": (edge(0, type="S->D"), ['edges[0] ("T0" -> "S0")', "'S->D' contradicts", "T->S"]),
    "declared type unknown": (edge(0, type="T-S"), ['edges[0] ("T0" -> "S0")', "'T-S' is not an edge type"]),
    "dangling edge": (edge(1, dst="D9"), ['edges[1] ("S0" -> "D9")', "dangling", "'D9'"]),
    "duplicate node id": (
        add("nodes", {"id": "S1", "type": "S"}),
        ['nodes[6] (id "S1")', "duplicate node id", "nodes[2]"],
    ),
    "duplicate edge": (
        add("edges", {"src": "S0", "dst": "D0"}),
        ['edges[7] ("S0" -> "D0")', "duplicate edge", "edges[1]"],
    ),
    "self-loop": (add("edges", {"src": "S1", "dst": "S1"}), ['edges[7] ("S1" -> "S1")', "self-loop"]),
    "negative capacity": (node(2, capacity={**FULL, "S->S/in": -1}), ['nodes[2] (id "S1")', "S->S/in", "-1"]),
    "float capacity": (
        node(2, capacity={**FULL, "S->S/in": 2.5}),
        ['nodes[2] (id "S1")', "non-negative integer", "2.5"],
    ),
    "string capacity": (
        node(2, capacity={**FULL, "S->S/in": "3"}),
        ['nodes[2] (id "S1")', "non-negative integer", "'3'"],
    ),
    "bool capacity": (
        node(2, capacity={**FULL, "S->S/in": True}),
        ['nodes[2] (id "S1")', "non-negative integer", "True"],
    ),
    "partial capacity": (node(2, capacity={"T->S/in": 3}), ['nodes[2] (id "S1")', "lacks slots", "D->S/in"]),
    "unknown capacity slot": (
        node(2, capacity={**FULL, "T->X/in": 3}),
        ['nodes[2] (id "S1")', "unknown capacity slot 'T->X/in'"],
    ),
    "capacity below degree": (
        node(2, capacity={**FULL, "T->S/in": 0}),
        ['nodes[2] (id "S1")', "T->S/in is 0", "has 1"],
    ),
    "standby with an edge": (add("edges", {"src": "S0", "dst": "S2"}), ['edges[7] ("S0" -> "S2")', "'S2' is standby"]),
    "missing node type": (drop("nodes", 3, "type"), ['nodes[3] (id "D0")', "missing required field 'type'"]),
    "missing node id": (drop("nodes", 3, "id"), ["nodes[3]: missing required field 'id'"]),
    "missing edge dst": (drop("edges", 2, "dst"), ["edges[2]: missing required field 'dst'"]),
    "missing nodes": (drop("nodes"), ["missing required field 'nodes'"]),
    "missing version": (drop("version"), ["missing required field 'version'"]),
    "unsupported version": (lambda doc: doc.update(version=2), ["unsupported version 2"]),
    "other format": (lambda doc: doc.update(format="gexf"), ["unsupported format 'gexf'"]),
    "id not a string": (node(4, id=7), ["nodes[4] (id 7)", "id must be a non-empty string"]),
    "node not an object": (lambda doc: doc["nodes"].__setitem__(0, "T0"), ["nodes[0]: must be a JSON object"]),
    "no nodes": (lambda doc: doc.update(nodes=[], edges=[]), ["at least one node"]),
    "meta not an object": (lambda doc: doc.update(meta=[1]), ["meta must be an object"]),
}


@pytest.mark.parametrize("case", JSON_REFUSALS)
def test_json_refusal(tmp_path, case):
    mutate, expected = JSON_REFUSALS[case]
    doc = copy.deepcopy(BASE)
    mutate(doc)
    message = refusal(write(tmp_path, doc))
    for text in expected:
        assert text in message


def test_malformed_json_names_line_and_column(tmp_path):
    message = refusal(write(tmp_path, '{"format": "aus-topology",\n "version": 1,\n "nodes": [}\n'))
    assert "line 3, column 12" in message and "malformed JSON" in message


def test_top_level_must_be_an_object(tmp_path):
    assert "top level must be a JSON object" in refusal(write(tmp_path, "[1, 2]"))


def test_unknown_extension(tmp_path, net):
    with pytest.raises(TopologyError, match=r"x\.txt: unsupported file extension '\.txt'"):
        topology_io.load(tmp_path / "x.txt")
    with pytest.raises(TopologyError, match="unsupported file extension"):
        topology_io.save(net, tmp_path / "x.gml")


# ----- GraphML refusals --------------------------------------------------------------
GRAPHML = """<?xml version="1.0" encoding="UTF-8"?>
<graphml xmlns="http://graphml.graphdrawing.org/xmlns">
  <key id="t" for="node" attr.name="type" attr.type="string"/>
  <key id="s" for="node" attr.name="state" attr.type="string"><default>active</default></key>
  <key id="c" for="node" attr.name="cap_T->S_in" attr.type="int"/>
  <key id="v" for="graph" attr.name="version" attr.type="int"/>
  <key id="e" for="edge" attr.name="type" attr.type="string"/>
  <graph edgedefault="directed">
    <data key="v">1</data>
    <node id="T0"><data key="t">T</data></node>
    <node id="S0"><data key="t">S</data></node>
    <node id="D0"><data key="t">D</data></node>
    <node id="I0"><data key="t">I</data></node>
    <node id="S1"><data key="t">S</data><data key="s">standby</data></node>
    <edge source="T0" target="S0"/>
    <edge id="e1" source="S0" target="D0"><data key="e">S->D</data></edge>
    <edge source="D0" target="I0"/>
    <edge source="I0" target="T0"/>
  </graph>
</graphml>
"""


def test_hand_written_graphml_loads(tmp_path):
    topology = topology_io.load(write(tmp_path, GRAPHML, "g.graphml"))
    assert topology.names == ("T0", "S0", "D0", "I0", "S1")
    assert topology.node_state.tolist() == [0, 0, 0, 0, 2]
    assert SwarmState(topology).performance() == 1
    assert topology.capacity[4].tolist() == topology.capacity[1].tolist()  # the median of one active S


GRAPHML_REFUSALS = {
    "unknown node type": (
        ('<node id="D0"><data key="t">D', '<node id="D0"><data key="t">X'),
        ['node "D0" (line 12)', "unknown type 'X'"],
    ),
    "unknown state": (
        ('<data key="s">standby', '<data key="s">asleep'),
        ['node "S1" (line 14)', "unknown state 'asleep'"],
    ),
    "edge type not in SPEC": (
        ('source="I0" target="T0"', 'source="I0" target="S0"'),
        ['edge "I0" -> "S0" (line 18)', "no I->S edge type"],
    ),
    "declared type contradicts": (
        ('"e">S->D', '"e">D->I'),
        ['edge "S0" -> "D0" (id "e1", line 16)', "'D->I' contradicts"],
    ),
    "dangling edge": (('target="I0"', 'target="Z9"'), ['edge "D0" -> "Z9" (line 17)', "dangling", "'Z9'"]),
    "duplicate node id": (
        ('<node id="I0">', '<node id="D0">'),
        ['node "D0" (line 13)', "duplicate node id", "line 12"],
    ),
    "duplicate edge": (
        ('source="D0" target="I0"', 'source="T0" target="S0"'),
        ['edge "T0" -> "S0" (line 17)', "duplicate edge", "line 15"],
    ),
    "self-loop": (('source="D0" target="I0"', 'source="D0" target="D0"'), ['edge "D0" -> "D0" (line 17)', "self-loop"]),
    "non-integer capacity": (
        ('"t">T</data>', '"t">T</data><data key="c">2.5</data>'),
        ['node "T0" (line 10)', "cap_T->S_in", "'2.5'"],
    ),
    "negative capacity": (
        ('"t">T</data>', '"t">T</data><data key="c">-1</data>'),
        ['node "T0" (line 10)', "cap_T->S_in", "-1"],
    ),
    "missing node type": (
        ('<node id="I0"><data key="t">I</data>', '<node id="I0">'),
        ['node "I0" (line 13)', "missing required field 'type'"],
    ),
    "missing edge target": ((' target="T0"', ""), ['edge "I0" -> null (line 18)', "missing required field 'dst'"]),
    "undeclared data key": (('<data key="v">', '<data key="q">'), ["data (line 9)", "undeclared key 'q'"]),
    "unsupported version": (('"v">1<', '"v">2<'), ["unsupported version 2"]),
    "undirected graph": (('edgedefault="directed"', 'edgedefault="undirected"'), ["graph (line 8)", "directed"]),
    "malformed XML": (('"v">1</data>', '"v">1</dat>'), ["line 9, column ", "malformed XML", "mismatched tag"]),
    "not GraphML": (("<graphml ", "<gexf "), ["not a GraphML file"]),
}


@pytest.mark.parametrize("case", GRAPHML_REFUSALS)
def test_graphml_refusal(tmp_path, case):
    (old, new), expected = GRAPHML_REFUSALS[case]
    assert old in GRAPHML
    text = GRAPHML.replace(old, new, 1)
    if case == "not GraphML":
        text = text.replace("</graphml>", "</gexf>")
    message = refusal(write(tmp_path, text, "g.graphml"))
    for piece in expected:
        assert piece in message


# ----- networkx refusals -------------------------------------------------------------
def test_networkx_refusals():
    with pytest.raises(TopologyError, match="networkx graph: the graph must be directed"):
        topology_io.from_networkx(nx.Graph())
    multi = nx.MultiDiGraph()
    multi.add_node("T0", type="T")
    multi.add_node("S0", type="S")
    multi.add_edges_from([("T0", "S0"), ("T0", "S0")])
    with pytest.raises(TopologyError, match='edge "T0" -> "S0": duplicate edge'):
        topology_io.from_networkx(multi)
    untyped = nx.DiGraph([(1, 2)])
    with pytest.raises(TopologyError, match="node \"1\": missing required field 'type'"):
        topology_io.from_networkx(untyped)


# ----- aus-topology ------------------------------------------------------------------
SUMMARY_KEYS = {"nodes", "edges", "by_type", "edges_by_type", "loops", "subswarms", "seed"}


def run(capsys, *argv):
    code = topology_main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_demo_json(capsys):
    code, out, _ = run(capsys, "--demo", "--json")
    summary = json.loads(out)
    assert code == 0 and set(summary) == SUMMARY_KEYS
    assert (summary["nodes"], summary["edges"], summary["seed"], summary["subswarms"]) == (185, 399, 0, 5)
    assert summary["by_type"]["D"] == {"active": 15, "standby": 5, "failed": 0}
    assert summary["edges_by_type"]["D->D"] == 14
    assert summary["loops"] == SwarmState(demo()).performance()


def test_cli_default_is_the_demo_as_a_table(capsys):
    code, out, _ = run(capsys)
    assert code == 0
    assert out.startswith("185 nodes, 399 edges, f_0 = ")
    assert "S->D 60" in out and "seed 0" in out


def test_cli_generator(capsys):
    code, out, _ = run(capsys, "--nodes", "300", "--seed", "4", "--json")
    summary = json.loads(out)
    assert code == 0 and summary["nodes"] == 300 and summary["seed"] == 4


@pytest.mark.parametrize("suffix", [".json", ".graphml"])
def test_cli_save_then_load(capsys, tmp_path, suffix):
    path = str(tmp_path / f"swarm{suffix}")
    code, out, _ = run(capsys, "--nodes", "200", "--seed", "2", "--json", "--save", path)
    saved = json.loads(out)
    assert code == 0 and saved.pop("saved") == path
    code, out, _ = run(capsys, "--file", path, "--json")
    assert code == 0 and json.loads(out) == saved


@pytest.mark.parametrize(
    "argv, expected",
    [
        (["--nodes", "7"], "at least 8"),
        (["--nodes", "many"], "expected an integer"),
        (["--demo", "--nodes", "200"], "not allowed with argument --demo"),
        (["--file", "a.json", "--seed", "1"], "--seed goes with the generator"),
        (["--demo", "--seed", "1"], "--seed goes with the generator"),
        (["--save", "out.txt"], "unsupported file extension '.txt'"),
        (["--file", "in.gml"], "unsupported file extension '.gml'"),
    ],
)
def test_cli_argument_errors(capsys, argv, expected):
    with pytest.raises(SystemExit) as info:
        topology_main(argv)
    assert info.value.code == 2
    assert expected in capsys.readouterr().err


def test_cli_bad_file_is_one_error_line(capsys, tmp_path):
    doc = copy.deepcopy(BASE)
    doc["nodes"][1]["type"] = "Q"
    path = write(tmp_path, doc)
    code, out, err = run(capsys, "--file", str(path))
    assert code == 2 and out == ""
    assert err.startswith(f"aus-topology: error: {path}: nodes[1]") and "Traceback" not in err
    code, _, err = run(capsys, "--file", str(tmp_path / "none.json"))
    assert (
        code == 2 and err == f"aus-topology: error: cannot read {tmp_path / 'none.json'}: No such file or directory\n"
    )
    code, _, err = run(capsys, "--save", str(tmp_path / "no" / "dir.json"))
    assert (
        code == 2
        and err == f"aus-topology: error: cannot write {tmp_path / 'no' / 'dir.json'}: No such file or directory\n"
    )


def test_cli_entry_point():
    exe = Path(sys.executable).with_name("aus-topology")
    done = subprocess.run([str(exe), "--demo", "--json"], capture_output=True, text=True, timeout=60, check=True)
    summary = json.loads(done.stdout)
    assert set(summary) == SUMMARY_KEYS
    assert (summary["nodes"], summary["edges"]) == (185, 399)


def test_the_example_swarm_of_the_readme_is_the_generator_s(capsys):
    """docs/examples/swarm-40.graphml is what `aus-topology --nodes 40 --seed 1 --save` writes."""
    example = Path(__file__).resolve().parents[1] / "docs" / "examples" / "swarm-40.graphml"
    loaded, generated = topology_io.load(example), generate(40, seed=1)
    assert loaded.names == generated.names
    for name in ("node_type", "node_state", "capacity", "src", "dst", "edge_type"):
        assert np.array_equal(getattr(loaded, name), getattr(generated, name)), name
    code, out, _ = run(capsys, "--file", str(example))
    assert code == 0 and "40 nodes, 86 edges, f_0 = 18 operation loops" in out

"""Load and save swarm topologies (SPEC 2.1) as JSON, GraphML or networkx graphs.

JSON format, version 1 (what `save_json` writes, one node or edge per line)::

    {"format": "aus-topology", "version": 1,
     "meta": {"seed": 0, "subswarms": 5},
     "nodes": [{"id": "S0", "type": "S", "state": "active",
                "capacity": {"T->S/out": 0, "T->S/in": 3, ..., "D->S/in": 2}}],
     "edges": [{"src": "T0", "dst": "S0", "type": "T->S"}]}

- Required: "format", "version", "nodes", "edges"; per node "id" (a unique string) and
  "type" ("S", "D", "I", "T"); per edge "src" and "dst" (node ids).
- Optional: "meta" (any JSON object, kept as `Topology.meta`); a node's "state"
  ("active", the default, "standby" or "failed"); an edge's "type" (it follows from the
  endpoint types, SPEC 2.1; when given it must match).
- A node's "capacity" gives all 14 slots "<edge type>/<out|in>" as non-negative integers,
  or is left out: then it is derived from the file's edges exactly as the generator does
  (`topology.slot_degrees` + `topology.capacities_from_degrees`).
- Other fields are ignored. Node order is kept; edges are stored sorted (see `Topology`).

GraphML and networkx: a directed graph whose nodes carry "type", "state" and one integer
per capacity slot named "cap_<edge type>_<out|in>" (e.g. "cap_T->S_in"; all or none),
and whose edges carry "type". Graph attributes "format" and "version" are optional but
checked when present; "meta" is a JSON string in GraphML and a dict in networkx.

Every format is checked by the same rules; besides malformed input, a missing required
field and an unsupported format or version, these are refused: unknown node types or
states, edges with no SPEC 2.1 type or a declared type that contradicts the endpoints,
dangling edges, duplicate node ids, duplicate edges, self-loops, capacities that are not
non-negative integers, standby nodes with edges (a spare has none, SPEC 2.1) and nodes
with more links on a slot than its capacity. Each refusal is a `TopologyError` whose
message starts with the file path and names the item: `nodes[12] (id "S12")` or
`edges[3] ("T0" -> "S0")` in JSON, `node "S12" (line 40)` in GraphML.

A valid file need not be a swarm episodes can run on: `check_mission` (and `load_swarm`,
which every command loading a swarm uses) also refuses a type with no active node and a
swarm with no operation loop (f_0 = 0), and warns about active targets on no loop.
Files are written atomically (a temporary file, then renamed over the target).
"""

from __future__ import annotations

import json
import numbers
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple
from xml.parsers import expat

import networkx as nx
import numpy as np

from .model import EDGE_TYPE_NAMES, IN, N_EDGE_TYPES, N_SLOTS, OUT, NodeState, NodeType, edge_type_of, slot
from .outputs import atomic_write, write_atomically
from .topology import Topology, capacities_from_degrees, slot_degrees

FORMAT = "aus-topology"
VERSION = 1
SUFFIXES = (".json", ".graphml")

_SLOT_PARTS = {
    slot(e, d): (EDGE_TYPE_NAMES[e], name) for e in range(N_EDGE_TYPES) for d, name in ((OUT, "out"), (IN, "in"))
}
SLOT_KEYS = tuple(f"{e}/{d}" for e, d in (_SLOT_PARTS[s] for s in range(N_SLOTS)))  # JSON capacity keys
SLOT_ATTRS = tuple(f"cap_{e}_{d}" for e, d in (_SLOT_PARTS[s] for s in range(N_SLOTS)))  # GraphML/networkx
_SLOT_OF = {**{k: s for s, k in enumerate(SLOT_KEYS)}, **{a: s for s, a in enumerate(SLOT_ATTRS)}}
_TYPES = {t.name: t for t in NodeType}
_STATES = {s.name.lower(): s for s in NodeState}


class TopologyError(ValueError):
    """A topology that cannot be loaded. The message is "<path>: <item>: <problem>"."""


class _Record(NamedTuple):
    """One parsed node or edge, in the form every format is validated in."""

    where: str  # how messages name it, e.g. 'nodes[12] (id "S12")' or 'node "S12" (line 40)'
    fields: dict  # node: id, type, state, capacity ({slot key: value}); edge: src, dst, type


def _error(source: str, where: str, problem: str) -> TopologyError:
    return TopologyError(f"{source}: {where}: {problem}")


# ----- the one validation, shared by all formats -----------------------------------
def _build(source: str, nodes: list[_Record], edges: list[_Record], meta: dict) -> Topology:
    """Check parsed records against SPEC 2.1 and assemble the Topology."""
    if not nodes:
        raise TopologyError(f"{source}: a topology needs at least one node")
    index: dict[str, int] = {}
    names, types, states, given = [], [], [], {}
    for rec in nodes:
        name = _text(source, rec, "id")
        if name in index:
            raise _error(source, rec.where, f"duplicate node id (first at {nodes[index[name]].where})")
        index[name] = len(names)
        names.append(name)
        types.append(_choice(source, rec, "type", _TYPES))
        states.append(_choice(source, rec, "state", _STATES, default=NodeState.ACTIVE))
        if rec.fields.get("capacity") is not None:
            given[index[name]] = _capacity_row(source, rec)
    node_type = np.array(types, np.int8)
    node_state = np.array(states, np.int8)

    first_at: dict[tuple[int, int], str] = {}
    links = []  # (src, dst, edge type)
    for rec in edges:
        s, d = (_endpoint(source, rec, key, index) for key in ("src", "dst"))
        if s == d:
            raise _error(source, rec.where, "self-loop")
        pair = f"{NodeType(node_type[s]).name}->{NodeType(node_type[d]).name}"
        k = edge_type_of(node_type[s], node_type[d])
        if k is None:
            raise _error(source, rec.where, f"SPEC 2.1 has no {pair} edge type")
        declared = rec.fields.get("type")
        if declared is not None and declared != EDGE_TYPE_NAMES[k]:
            kind = "contradicts its endpoint types" if declared in EDGE_TYPE_NAMES else "is not an edge type"
            raise _error(source, rec.where, f"declared type {declared!r} {kind} ({pair})")
        for end in (s, d):
            if node_state[end] == NodeState.STANDBY:
                raise _error(source, rec.where, f"endpoint {names[end]!r} is standby, and standby nodes have no edges")
        if (s, d) in first_at:
            raise _error(source, rec.where, f"duplicate edge (first at {first_at[(s, d)]})")
        first_at[(s, d)] = rec.where
        links.append((s, d, k))

    src, dst, edge_type = np.array(links, np.int64).reshape(-1, 3).T
    degree = slot_degrees(len(names), src, dst, edge_type)
    capacity = capacities_from_degrees(degree, node_type, node_state)
    for i, row in given.items():
        over = np.flatnonzero(degree[i] > row)
        if over.size:
            key = SLOT_KEYS[over[0]]
            raise _error(
                source,
                nodes[i].where,
                f"capacity {key} is {row[over[0]]} but the node has {degree[i, over[0]]} {key} links",
            )
        capacity[i] = row
    return Topology(tuple(names), node_type, node_state, capacity, src, dst, edge_type, meta)


def _text(source: str, rec: _Record, key: str) -> str:
    value = rec.fields.get(key)
    if value is None:
        raise _error(source, rec.where, f"missing required field {key!r}")
    if not isinstance(value, str) or not value:
        raise _error(source, rec.where, f"{key} must be a non-empty string, got {value!r}")
    return value


def _choice(source: str, rec: _Record, key: str, table: dict, default=None):
    value = rec.fields.get(key)
    if value is None and default is not None:
        return default
    if value is None:
        raise _error(source, rec.where, f"missing required field {key!r}")
    if not isinstance(value, str) or value not in table:
        raise _error(source, rec.where, f"unknown {key} {value!r} (expected one of {', '.join(map(repr, table))})")
    return table[value]


def _endpoint(source: str, rec: _Record, key: str, index: dict[str, int]) -> int:
    name = _text(source, rec, key)
    if name not in index:
        raise _error(source, rec.where, f"dangling edge: {key} {name!r} is not a node id")
    return index[name]


def _capacity_row(source: str, rec: _Record) -> np.ndarray:
    capacity = rec.fields["capacity"]
    if not isinstance(capacity, dict):
        raise _error(source, rec.where, f"capacity must map slots to integers, got {capacity!r}")
    row = np.full(N_SLOTS, -1, np.int64)
    for key, value in capacity.items():
        if key not in _SLOT_OF:
            raise _error(
                source, rec.where, f"unknown capacity slot {key!r} (slots look like 'T->S/in' or 'cap_T->S_in')"
            )
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 0:
            raise _error(source, rec.where, f"capacity {key} must be a non-negative integer, got {value!r}")
        row[_SLOT_OF[key]] = value
    missing = [SLOT_KEYS[s] for s in np.flatnonzero(row < 0)]
    if missing:
        raise _error(source, rec.where, f"capacity lacks slots {', '.join(missing)} (give all {N_SLOTS} or none)")
    return row


def _check_header(source: str, attrs: dict, required: bool) -> None:
    for key, expected in (("format", FORMAT), ("version", VERSION)):
        value = attrs.get(key)
        if value is None and required:
            raise TopologyError(f"{source}: missing required field {key!r}")
        if value is not None and (value != expected or isinstance(value, bool)):
            raise TopologyError(f"{source}: unsupported {key} {value!r} (this reader knows {key} {expected!r})")


def _meta(source: str, value) -> dict:
    """The meta object: absent, a dict, or (GraphML) a JSON string holding one."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as exc:
            raise TopologyError(f"{source}: meta is not valid JSON ({exc.msg})") from None
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise TopologyError(f"{source}: meta must be an object, got {value!r}")
    return dict(value)


def _attr_fields(attrs: dict) -> dict:
    """Record fields from flat attributes (GraphML data, networkx): type, state, cap_*."""
    fields = {key: attrs[key] for key in ("type", "state") if key in attrs}
    capacity = {key: value for key, value in attrs.items() if isinstance(key, str) and key.startswith("cap_")}
    if capacity:
        fields["capacity"] = capacity
    return fields


# ----- the topology as plain items, shared by all writers --------------------------
def _node_items(topology: Topology) -> Iterator[tuple[str, str, str, list[int]]]:
    """(id, type, state, capacity row) per node."""
    for i, name in enumerate(topology.names):
        state = NodeState(topology.node_state[i]).name.lower()
        yield name, NodeType(topology.node_type[i]).name, state, topology.capacity[i].tolist()


def _edge_items(topology: Topology) -> Iterator[tuple[str, str, str]]:
    """(src id, dst id, edge type) per edge."""
    for s, d, k in zip(topology.src.tolist(), topology.dst.tolist(), topology.edge_type.tolist()):
        yield topology.names[s], topology.names[d], EDGE_TYPE_NAMES[k]


# ----- networkx --------------------------------------------------------------------
def to_networkx(topology: Topology) -> nx.DiGraph:
    """A DiGraph with the attributes described in the module docstring."""
    graph = nx.DiGraph(format=FORMAT, version=VERSION, meta=dict(topology.meta))
    for name, node_type, state, row in _node_items(topology):
        graph.add_node(name, type=node_type, state=state, **dict(zip(SLOT_ATTRS, row)))
    graph.add_edges_from((s, d, {"type": k}) for s, d, k in _edge_items(topology))
    return graph


def from_networkx(graph: nx.DiGraph, source: str = "networkx graph") -> Topology:
    """The Topology of a directed networkx graph; node keys become ids (as strings)."""
    if not graph.is_directed():
        raise TopologyError(f"{source}: the graph must be directed")
    _check_header(source, graph.graph, required=False)
    nodes = [
        _Record(f"node {json.dumps(str(n))}", {**_attr_fields(a), "id": str(n)}) for n, a in graph.nodes(data=True)
    ]
    edges = [
        _Record(f"edge {json.dumps(str(s))} -> {json.dumps(str(d))}", {**_attr_fields(a), "src": str(s), "dst": str(d)})
        for s, d, a in graph.edges(data=True)
    ]
    return _build(source, nodes, edges, _meta(source, graph.graph.get("meta")))


# ----- JSON ------------------------------------------------------------------------
def save_json(topology: Topology, path) -> None:
    """Write the JSON format of the module docstring, one node or edge per line."""
    nodes = [
        {"id": name, "type": t, "state": state, "capacity": dict(zip(SLOT_KEYS, row))}
        for name, t, state, row in _node_items(topology)
    ]
    edges = [{"src": s, "dst": d, "type": k} for s, d, k in _edge_items(topology)]
    parts = [f'"format": {json.dumps(FORMAT)}', f'"version": {VERSION}', f'"meta": {json.dumps(topology.meta)}']
    for key, items in (("nodes", nodes), ("edges", edges)):
        parts.append(f'"{key}": [\n' + ",\n".join("  " + json.dumps(item) for item in items) + "\n ]")
    write_atomically(path, "{" + ",\n ".join(parts) + "\n}\n")


def load_json(path) -> Topology:
    """Read and validate a JSON topology file."""
    source = str(path)
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise TopologyError(f"{source}: line {exc.lineno}, column {exc.colno}: malformed JSON: {exc.msg}") from None
    except UnicodeDecodeError as exc:
        raise TopologyError(f"{source}: malformed JSON: not UTF-8 ({exc.reason} at byte {exc.start})") from None
    if not isinstance(doc, dict):
        raise TopologyError(f"{source}: malformed topology: the top level must be a JSON object")
    _check_header(source, doc, required=True)

    def describe_node(item: dict) -> str:
        return f" (id {json.dumps(item['id'])})" if "id" in item else ""

    def describe_edge(item: dict) -> str:
        return f" ({json.dumps(item['src'])} -> {json.dumps(item['dst'])})" if "src" in item and "dst" in item else ""

    nodes = _json_records(source, doc, "nodes", describe_node)
    edges = _json_records(source, doc, "edges", describe_edge)
    return _build(source, nodes, edges, _meta(source, doc.get("meta")))


def _json_records(source: str, doc: dict, key: str, describe) -> list[_Record]:
    items = doc.get(key)
    if items is None:
        raise TopologyError(f"{source}: missing required field {key!r}")
    if not isinstance(items, list):
        raise TopologyError(f"{source}: {key} must be a list")
    records = []
    for i, item in enumerate(items):
        if not isinstance(item, dict):
            raise _error(source, f"{key}[{i}]", "must be a JSON object")
        records.append(_Record(f"{key}[{i}]{describe(item)}", item))
    return records


# ----- GraphML ---------------------------------------------------------------------
def save_graphml(topology: Topology, path) -> None:
    """Write GraphML (via networkx), meta as a JSON string graph attribute."""
    graph = to_networkx(topology)
    graph.graph["meta"] = json.dumps(topology.meta)  # GraphML attributes are scalars
    with atomic_write(path, "wb") as file:
        nx.write_graphml(graph, file)


def load_graphml(path) -> Topology:
    """Read and validate a GraphML topology file, naming line numbers in errors."""
    source = str(path)
    reader = _GraphMLReader(source)
    reader.parse(Path(path).read_bytes())
    _check_header(source, reader.graph, required=False)
    return _build(source, reader.records("node"), reader.records("edge"), _meta(source, reader.graph.get("meta")))


class _GraphMLReader:
    """A streaming GraphML reader that keeps line numbers (networkx.read_graphml drops them).

    It reads keys (with defaults), one directed graph, its nodes and edges and their
    data; int/long data become ints, everything else stays a string.
    """

    def __init__(self, source: str):
        self.source = source
        self.keys: dict[str, dict] = {}  # key id -> {"for", "name", "type", "default"}
        self.graph: dict = {}  # graph data
        self.graph_seen = False
        self.items: dict[str, list[tuple[str, dict, dict]]] = {"node": [], "edge": []}  # (where, ids, data)
        self.owner: dict = self.graph  # receives the next <data>
        self.text: list[str] | None = None  # collecting character data
        self.key: dict | None = None  # the <key> or <data> key being read
        self.depth = 0
        self.parser = expat.ParserCreate(namespace_separator=" ")
        self.parser.StartElementHandler = self._start
        self.parser.EndElementHandler = self._end
        self.parser.CharacterDataHandler = self._chars

    def parse(self, data: bytes) -> None:
        try:
            self.parser.Parse(data, True)
        except expat.ExpatError as exc:
            message = expat.ErrorString(exc.code)
            raise TopologyError(
                f"{self.source}: line {exc.lineno}, column {exc.offset + 1}: malformed XML: {message}"
            ) from None

    def records(self, kind: str) -> list[_Record]:
        defaults = {
            k["name"]: k["default"]
            for k in self.keys.values()
            if k["for"] in (kind, "all") and k["default"] is not None
        }
        return [_Record(where, {**_attr_fields({**defaults, **data}), **ids}) for where, ids, data in self.items[kind]]

    def _fail(self, what: str, problem: str) -> TopologyError:
        return _error(self.source, f"{what} (line {self.parser.CurrentLineNumber})", problem)

    def _start(self, name: str, attrs: dict) -> None:
        tag = name.rsplit(" ", 1)[-1]
        self.depth += 1
        if self.depth == 1 and tag != "graphml":
            raise self._fail(f"<{tag}>", "not a GraphML file (the root element must be <graphml>)")
        line = self.parser.CurrentLineNumber
        if tag == "key":
            self.key = self.keys[attrs.get("id", "")] = {
                "for": attrs.get("for", "all"),
                "name": attrs.get("attr.name", attrs.get("id", "")),
                "type": attrs.get("attr.type", "string"),
                "default": None,
            }
        elif tag == "default":
            self.text = []
        elif tag == "graph":
            if self.graph_seen:
                raise self._fail("graph", "only one graph per file is supported (no nested graphs)")
            self.graph_seen = True
            if attrs.get("edgedefault") != "directed":
                raise self._fail(
                    "graph", f'edges must be directed (edgedefault="directed"), got {attrs.get("edgedefault")!r}'
                )
        elif tag == "node":
            node_id = attrs.get("id")
            where = f"node {json.dumps(node_id)} (line {line})" if node_id else f"node (line {line})"
            self.owner = {}
            self.items["node"].append((where, {"id": node_id}, self.owner))
        elif tag == "edge":
            src, dst = attrs.get("source"), attrs.get("target")
            named = f" (id {json.dumps(attrs['id'])}, line {line})" if "id" in attrs else f" (line {line})"
            where = f"edge {json.dumps(src)} -> {json.dumps(dst)}{named}"
            if attrs.get("directed") == "false":
                raise _error(self.source, where, "undirected edge (edges must be directed)")
            self.owner = {}
            self.items["edge"].append((where, {"src": src, "dst": dst}, self.owner))
        elif tag == "data":
            self.key = self.keys.get(attrs.get("key", ""))
            if self.key is None:
                raise self._fail("data", f"undeclared key {attrs.get('key')!r}")
            self.text = []

    def _end(self, name: str) -> None:
        tag = name.rsplit(" ", 1)[-1]
        self.depth -= 1
        if tag in ("data", "default"):
            text = "".join(self.text).strip()
            value = int(text) if self.key["type"] in ("int", "long") and _is_int(text) else text
            if tag == "default":
                self.key["default"] = value
            else:
                self.owner[self.key["name"]] = value
            self.text = None
        elif tag in ("node", "edge"):
            self.owner = self.graph

    def _chars(self, data: str) -> None:
        if self.text is not None:
            self.text.append(data)


def _is_int(text: str) -> bool:
    return text.lstrip("+-").isdigit()


# ----- the mission: a swarm whose resilience is defined -------------------------------
TARGETS_NAMED = 5  # unreachable targets named in a warning (all are counted)


def check_mission(topology: Topology, source: str = "topology") -> list[str]:
    """What a command that runs episodes needs beyond a valid file (SPEC 2.3): at least one
    active node of every type and at least one operation loop T->S->D->I->T (f_0 > 0; R
    divides by f_0). TopologyError, naming `source`, if not. Returns warnings for what is
    legal but likely a mistake: active targets on no loop (they never count toward f)."""
    from .swarm import SwarmState  # the loop counts; swarm imports nothing of this module

    for node_type in NodeType:
        of_type = topology.node_type == node_type
        if not of_type.any():
            raise TopologyError(
                f"{source}: no {node_type.name} node: every operation loop T->S->D->I->T needs one of each type (f_0 = 0)"
            )
        if not (of_type & (topology.node_state == NodeState.ACTIVE)).any():
            raise TopologyError(f"{source}: no active {node_type.name} node (only standby or failed ones): "
                                "no operation loop T->S->D->I->T can close (f_0 = 0)")  # fmt: skip
    state = SwarmState(topology)
    if state.performance() == 0:
        raise TopologyError(f"{source}: no operation loop T->S->D->I->T (f_0 = 0): resilience is undefined")
    targets = state.members[NodeType.T]
    stranded = targets[(state.loops() == 0) & (topology.node_state[targets] == NodeState.ACTIVE)]
    if not len(stranded):
        return []
    names = ", ".join(topology.names[t] for t in stranded[:TARGETS_NAMED]) + (
        ", ..." if len(stranded) > TARGETS_NAMED else ""
    )
    count, them = (f"{len(stranded)} active targets are", "them") if len(stranded) > 1 else ("1 active target is", "it")
    return [f"{source}: {count} on no operation loop ({names}): no recovery can make {them} count toward f"]


def load_swarm(path) -> tuple[Topology, list[str]]:
    """A swarm file for running episodes: `load`, then `check_mission` (TopologyError for
    either); (the topology, its warnings)."""
    topology = load(path)
    return topology, check_mission(topology, str(path))


# ----- by file extension -----------------------------------------------------------
def check_path(path) -> str:
    """The format of a topology path (its lower-case suffix), or TopologyError."""
    suffix = Path(path).suffix.lower()
    if suffix not in SUFFIXES:
        raise TopologyError(f"{path}: unsupported file extension {suffix!r} (use {' or '.join(SUFFIXES)})")
    return suffix


def load(path) -> Topology:
    """Load a .json or .graphml topology file."""
    return {".json": load_json, ".graphml": load_graphml}[check_path(path)](path)


def save(topology: Topology, path) -> None:
    """Save a topology as .json or .graphml, chosen by the path's extension."""
    {".json": save_json, ".graphml": save_graphml}[check_path(path)](topology, path)

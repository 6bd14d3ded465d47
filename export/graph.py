"""The map as a graph a planner can load (networkx): GraphML (``.graphml``) or node-link JSON (``.json``).

Nodes (ids are strings; every attribute is a scalar, as GraphML requires; no attribute is called ``id``, which
node-link JSON uses for the node itself):

* ``landmark_<id>``: ``node_type`` "landmark", ``landmark_id``, ``kind`` (planar, compact, ground), ``x y z`` (centre),
  ``size``, ``num_views``, ``num_keyframes``, ``colour``;
* ``keyframe_<id>``: ``node_type`` "keyframe", ``keyframe_id``, ``name``, ``index`` (recording order), ``x y z`` (camera
  centre), ``walk`` (its walk's label), ``timestamp`` (only when the recording has one).

Edges (a multigraph: two nodes may share edges of different kinds; ``kind`` is also the edge key):

* ``covisibility`` (landmark-landmark): ``weight`` = keyframes that see both; ``route`` (landmark-landmark):
  ``weight`` = 1 / frames between them; both with ``distance`` (centre to centre), from the map's edges;
* ``observation`` (landmark-keyframe): the keyframe's detector boxes of the landmark, ``weight`` = the landmark
  points inside them, ``distance`` camera centre to landmark centre;
* ``walk`` (keyframe-keyframe): consecutive keyframes of one walk's recording, ``weight`` 1, ``distance`` between
  centres (none between two walks of a site).

Graph attributes: ``format`` "landmark-map graph" (the signature), ``units``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import networkx as nx
import numpy as np

from export.files import write_bytes_atomic, write_text_atomic
from landmarks.types import LandmarkMap

FORMAT = "landmark-map graph"
# The graph attribute "format", before the nodes, as each file format spells it (files.check_overwritable): a GraphML
# export replaces only a GraphML export, a JSON one only a JSON one.
SIGNATURES = {"graphml": f">{FORMAT}</data>".encode(), "json": f'"format": "{FORMAT}"'.encode()}
GRAPH_FORMATS = ("graphml", "json")


def graph_format_of(path: str | os.PathLike, graph_format: str | None = None) -> str:
    """``graph_format`` when given, else from the suffix (.graphml, .json); ValueError when neither says."""
    if graph_format is not None:
        if graph_format not in GRAPH_FORMATS:
            raise ValueError(f"graph format {graph_format!r}: expected one of {GRAPH_FORMATS}")
        return graph_format
    suffix = Path(path).suffix.lower()
    if suffix in (".graphml", ".xml"):
        return "graphml"
    if suffix == ".json":
        return "json"
    raise ValueError(f"{path}: cannot tell the graph format from the suffix {suffix or '(none)'!r}; name the file "
                     ".graphml or .json, or give --graph-format")


def map_graph(landmark_map: LandmarkMap) -> nx.MultiGraph:
    graph = nx.MultiGraph(format=FORMAT, units=landmark_map.units)
    centre_of = {}
    for landmark in landmark_map.landmarks:
        node = f"landmark_{landmark.landmark_id}"
        centre = np.asarray(landmark.center, dtype=np.float64)
        centre_of[node] = centre
        graph.add_node(node, node_type="landmark", landmark_id=int(landmark.landmark_id), kind=landmark.kind,
                       x=float(centre[0]), y=float(centre[1]), z=float(centre[2]), size=float(landmark.size),
                       num_views=int(landmark.num_views), num_keyframes=len(landmark.keyframe_ids),
                       colour=landmark.colour_name)
    keyframes = sorted(landmark_map.keyframes, key=lambda k: k.index)
    walk_label = {w.walk_id: w.label for w in landmark_map.walks}
    for keyframe in keyframes:
        node = f"keyframe_{keyframe.keyframe_id}"
        centre = np.asarray(keyframe.world_from_cam[:3, 3], dtype=np.float64)
        centre_of[node] = centre
        attributes = dict(node_type="keyframe", keyframe_id=int(keyframe.keyframe_id), name=keyframe.name,
                          index=int(keyframe.index), x=float(centre[0]), y=float(centre[1]), z=float(centre[2]),
                          walk=walk_label.get(keyframe.walk_id, ""))
        if keyframe.timestamp is not None:
            attributes["timestamp"] = float(keyframe.timestamp)
        graph.add_node(node, **attributes)
    for edge in landmark_map.edges:
        graph.add_edge(f"landmark_{edge.landmark_a}", f"landmark_{edge.landmark_b}", key=edge.kind, kind=edge.kind,
                       weight=float(edge.weight), distance=float(edge.distance))
    observed: dict[tuple[str, str], list] = {}
    for view in landmark_map.views:
        pair = (f"landmark_{view.landmark_id}", f"keyframe_{view.keyframe_id}")
        entry = observed.setdefault(pair, [0, 0])
        entry[0] += int(view.num_points)
        entry[1] += 1
    for (landmark, keyframe), (points, boxes) in observed.items():
        graph.add_edge(landmark, keyframe, key="observation", kind="observation", weight=float(points), boxes=boxes,
                       distance=float(np.linalg.norm(centre_of[landmark] - centre_of[keyframe])))
    for a, b in zip(keyframes[:-1], keyframes[1:]):
        if a.walk_id != b.walk_id:  # a site's walks follow each other in the list, not on the ground
            continue
        na, nb = f"keyframe_{a.keyframe_id}", f"keyframe_{b.keyframe_id}"
        graph.add_edge(na, nb, key="walk", kind="walk", weight=1.0,
                       distance=float(np.linalg.norm(centre_of[na] - centre_of[nb])))
    return graph


def graphml_bytes(graph: nx.MultiGraph) -> bytes:
    return "\n".join(nx.generate_graphml(graph, prettyprint=True)).encode("utf-8") + b"\n"


def json_text(graph: nx.MultiGraph) -> str:
    document = nx.node_link_data(graph, edges="edges")  # networkx >= 3.4 names the list "edges"
    return json.dumps({"format": FORMAT, **document}, indent=1) + "\n"


def export_graph(landmark_map: LandmarkMap, path: str | os.PathLike, graph_format: str | None = None) -> None:
    graph = map_graph(landmark_map)
    if graph_format_of(path, graph_format) == "graphml":
        write_bytes_atomic(path, graphml_bytes(graph))
    else:
        write_text_atomic(path, json_text(graph))

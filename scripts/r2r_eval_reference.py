#!/usr/bin/env python3
"""Reference R2R evaluation, written independently of icod to cross-check `icod eval`.

Plain Python 3, standard library only. It follows R2R's own evaluators:

* the navigation graph is built as the Matterport3D Simulator's `load_nav_graphs`
  (tasks/R2R/utils.py) builds it: an undirected edge between two included viewpoints when
  one lists the other as unobstructed, weighted by the Euclidean distance of pose[3], pose[7],
  pose[11]; a viewpoint without edges is not in the graph;
* distances are single-source Dijkstra shortest-path lengths, as
  `networkx.all_pairs_dijkstra_path_length` gives them;
* NE, SR, OSR, TL and SPL as tasks/R2R/eval.py (`_score_item`, `score`) define them:
  success is NE < 3 m, SPL = SR * d(start, goal) / max(TL, d(start, goal)), and a move between
  two distinct viewpoints must follow an edge;
* nDTW and sDTW as VLN-DUET's `cal_dtw` (r2r/eval_utils.py) with the success of
  `_eval_item` (r2r/env.py), whose SPL also floors the denominator at 0.01;
* consecutive repeats of a viewpoint (the agent only turned) count once, since DUET scores
  paths of viewpoints.

Unlike eval.py, which silently skips them, a trajectory for an instr_id the annotations lack
is an error, as are two trajectories for one instr_id.

Usage:
    r2r_eval_reference.py --connectivity DIR --annotations FILE --trajectories FILE

prints {"episodes", "ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw"} (rates as fractions).
"""

import argparse
import heapq
import json
import math
import os
import sys

ERROR_MARGIN = 3.0


class EvalFailure(Exception):
    pass


def load_nav_graph(connectivity_dir, scan):
    """Adjacency {viewpoint: {neighbour: metres}} of one scan."""
    with open(os.path.join(connectivity_dir, "%s_connectivity.json" % scan)) as f:
        data = json.load(f)

    def position(item):
        p = item["pose"]
        return (p[3], p[7], p[11])

    graph = {}
    for i, item in enumerate(data):
        if not item["included"]:
            continue
        for j, conn in enumerate(item["unobstructed"]):
            if conn and data[j]["included"]:
                if not data[j]["unobstructed"][i]:
                    raise EvalFailure("scan %s: graph is not undirected at %s-%s"
                                      % (scan, item["image_id"], data[j]["image_id"]))
                a, b = position(item), position(data[j])
                weight = ((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2) ** 0.5
                u, v = item["image_id"], data[j]["image_id"]
                graph.setdefault(u, {})[v] = weight
                graph.setdefault(v, {})[u] = weight
    return graph


class Distances:
    """Shortest-path lengths of one graph, one Dijkstra per source on demand."""

    def __init__(self, graph):
        self.graph = graph
        self.rows = {}

    def row(self, source):
        if source not in self.rows:
            dist = {source: 0.0}
            done = set()
            heap = [(0.0, source)]
            while heap:
                d, u = heapq.heappop(heap)
                if u in done:
                    continue
                done.add(u)
                for v, w in self.graph[u].items():
                    nd = d + w
                    if nd < dist.get(v, math.inf):
                        dist[v] = nd
                        heapq.heappush(heap, (nd, v))
            self.rows[source] = dist
        return self.rows[source]

    def __call__(self, a, b):
        return self.row(a).get(b, math.inf)


def dtw(dist, prediction, reference):
    n, m = len(prediction), len(reference)
    table = [[math.inf] * (m + 1) for _ in range(n + 1)]
    table[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            best = min(table[i - 1][j], table[i][j - 1], table[i - 1][j - 1])
            table[i][j] = dist(prediction[i - 1], reference[j - 1]) + best
    return table[n][m]


def score_item(instr_id, graph, dist, gt_path, trajectory):
    if not trajectory:
        raise EvalFailure("instr_id %s: empty trajectory" % instr_id)
    viewpoints = [pose[0] for pose in trajectory]
    start, goal = gt_path[0], gt_path[-1]
    if viewpoints[0] != start:
        raise EvalFailure("instr_id %s: trajectory should include the start position %s"
                          % (instr_id, start))
    for vp in viewpoints:
        if vp not in graph:
            raise EvalFailure("instr_id %s: unknown viewpoint %s" % (instr_id, vp))
    path = [viewpoints[0]]
    for vp in viewpoints[1:]:
        if vp != path[-1]:
            if vp not in graph[path[-1]]:
                raise EvalFailure("instr_id %s: no edge between %s and %s"
                                  % (instr_id, path[-1], vp))
            path.append(vp)

    nav_error = dist(path[-1], goal)
    oracle_error = min(dist(vp, goal) for vp in path)
    length = 0.0
    for a, b in zip(path[:-1], path[1:]):
        length += dist(a, b)
    shortest = dist(start, goal)
    success = 1.0 if nav_error < ERROR_MARGIN else 0.0
    spl = success * shortest / max(length, shortest, 0.01)
    ndtw = math.exp(-dtw(dist, path, gt_path) / (ERROR_MARGIN * len(gt_path)))
    return {
        "ne": nav_error,
        "sr": success,
        "osr": 1.0 if oracle_error < ERROR_MARGIN else 0.0,
        "spl": spl,
        "tl": length,
        "ndtw": ndtw,
        "sdtw": success * ndtw,
    }


def evaluate(connectivity_dir, annotations_file, trajectories_file):
    with open(annotations_file) as f:
        annotations = json.load(f)
    gt = {}
    order = []
    for item in annotations:
        for j in range(len(item["instructions"])):
            instr_id = "%d_%d" % (item["path_id"], j)
            gt[instr_id] = item
            order.append(instr_id)
    graphs, distances = {}, {}
    for item in annotations:
        if item["scan"] not in graphs:
            graphs[item["scan"]] = load_nav_graph(connectivity_dir, item["scan"])
            distances[item["scan"]] = Distances(graphs[item["scan"]])

    with open(trajectories_file) as f:
        submission = json.load(f)
    trajectories = {}
    for entry in submission:
        instr_id = entry["instr_id"]
        if instr_id not in gt:
            raise EvalFailure("instr_id %s: not in the annotations" % instr_id)
        if instr_id in trajectories:
            raise EvalFailure("instr_id %s: more than one trajectory" % instr_id)
        trajectories[instr_id] = entry["trajectory"]
    missing = [i for i in order if i not in trajectories]
    if missing:
        raise EvalFailure("trajectories missing for %d instruction ids: %s"
                          % (len(missing), ", ".join(missing[:5])))

    scores = []
    for instr_id in order:
        item = gt[instr_id]
        scan = item["scan"]
        scores.append(score_item(instr_id, graphs[scan], distances[scan], item["path"],
                                 trajectories[instr_id]))
    n = len(scores)
    if n == 0:
        raise EvalFailure("nothing to evaluate")
    summary = {"episodes": n}
    for key in ("ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw"):
        summary[key] = sum(s[key] for s in scores) / n
    return summary


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--connectivity", required=True)
    parser.add_argument("--annotations", required=True)
    parser.add_argument("--trajectories", required=True)
    args = parser.parse_args()
    try:
        summary = evaluate(args.connectivity, args.annotations, args.trajectories)
    except EvalFailure as err:
        print("error: %s" % err, file=sys.stderr)
        return 1
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())

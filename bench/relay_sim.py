"""A discrete-event simulation of store-and-forward over breadcrumb relays (docs/relay.md), pure
Python, no I/O: beyond what one machine's namespaces can show, how delivery time and bytes per
hop grow with the number of hops and the share of time each hop is down.

Model (what `explorer relay` does, reduced to what decides time and bytes):
* nodes hold chunks; the Explorer holds all of them from t=0; a node pulls, over a link that is
  up, the first chunk in the bundle's priority order that the neighbour holds and it lacks;
  one transfer per link at a time, at `rate_Bps` x `efficiency` (goodput: loss, headers);
* every link alternates up and down independently: exponential durations with mean cycle
  `cycle_s`, down a share `outage` of the time (random phase, seeded);
* a link that comes up carries nothing for `reconnect_s` (Zenoh's reconnect, measured 0.5-1.4 s);
  a transfer cut by the link going down is lost: its bytes count as sent, the chunk is pulled
  again (that waste is what makes bytes per hop exceed the payload);
* `store_and_forward=False` is Zenoh's routers alone: a chunk moves only while every link of
  the path is up at once, end to end (the baseline relays are for).
Events: link toggles and transfer completions, in a heap.
"""

from __future__ import annotations

import heapq
import random
from dataclasses import dataclass, field


@dataclass
class Result:
    delivered_s: float | None  # when the Inspector held every chunk (None: not within horizon_s)
    link_bytes: dict[tuple[int, int], float]  # bytes sent over each link (cut transfers included)
    payload_bytes: int
    link_payload: dict[tuple[int, int], int] = field(default_factory=dict)  # chunk bytes delivered per link

    def hop_ratio(self) -> dict[tuple[int, int], float]:
        """Bytes sent over each link / chunk bytes it delivered."""
        return {k: self.link_bytes[k] / v for k, v in self.link_payload.items() if v}


def link_schedule(rng: random.Random, horizon_s: float, outage: float, cycle_s: float) -> list[float]:
    """Toggle times of one link, starting up; [] when it never goes down. A link starts down
    with probability `outage` (its phase), which the toggle list encodes as a toggle at 0."""
    if outage <= 0:
        return []
    if outage >= 1:
        return [0.0]
    mean_up, mean_down = (1 - outage) * cycle_s, outage * cycle_s
    t, up, toggles = 0.0, rng.random() >= outage, []
    if not up:
        toggles.append(0.0)
    while t < horizon_s:
        t += rng.expovariate(1.0 / (mean_up if up else mean_down))
        toggles.append(t)
        up = not up
    return toggles


def simulate(
    chunk_sizes: list[int],
    links: list[tuple[int, int]],
    source: int,
    sink: int,
    n_nodes: int,
    outage: float,
    seed: int,
    rate_Bps: float = 500_000.0,
    efficiency: float = 0.85,
    reconnect_s: float = 1.0,
    cycle_s: float = 60.0,
    horizon_s: float = 20_000.0,
    store_and_forward: bool = True,
) -> Result:
    """Deliver `chunk_sizes` (bytes, in priority order) from node `source` to node `sink` over
    undirected `links`. With `store_and_forward=False`, `links` must be a chain source..sink."""
    rng = random.Random(seed)
    schedules = {link: link_schedule(rng, horizon_s, outage, cycle_s) for link in links}
    rate = rate_Bps * efficiency
    if not store_and_forward:
        return _end_to_end(chunk_sizes, links, schedules, rate, reconnect_s, horizon_s)
    holds = [set() for _ in range(n_nodes)]
    holds[source] = set(range(len(chunk_sizes)))
    neighbours: dict[int, list[tuple[int, int]]] = {n: [] for n in range(n_nodes)}
    for link in links:
        a, b = link
        neighbours[a].append(link)
        neighbours[b].append(link)
    up = {link: True for link in links}
    ready_at = {link: 0.0 for link in links}  # reconnect: no transfer before this
    busy: dict[tuple[int, int], tuple[int, int, float, int]] = {}  # link -> (to, chunk, start, token)
    pulling: list[set[int]] = [set() for _ in range(n_nodes)]  # chunks in flight to each node
    link_bytes = {link: 0.0 for link in links}
    link_payload = {link: 0 for link in links}
    events: list[tuple[float, int, str, tuple]] = []
    counter = 0

    def push(t: float, kind: str, data: tuple) -> None:
        nonlocal counter
        counter += 1
        heapq.heappush(events, (t, counter, kind, data))

    for link, toggles in schedules.items():
        for t in toggles:
            push(t, "toggle", (link,))

    def start(link: tuple[int, int], now: float) -> None:
        if not up[link] or link in busy:
            return
        if now < ready_at[link]:
            push(ready_at[link], "ready", (link,))
            return
        a, b = link
        for to, frm in ((b, a), (a, b)):  # towards the node that lacks the first chunk
            for c in range(len(chunk_sizes)):
                if c in holds[frm] and c not in holds[to] and c not in pulling[to]:
                    pulling[to].add(c)
                    token = counter + 1
                    busy[link] = (to, c, now, token)
                    push(now + chunk_sizes[c] / rate, "done", (link, token))
                    return

    for link in links:
        start(link, 0.0)
    delivered = None
    while events:
        now, _, kind, data = heapq.heappop(events)
        if now > horizon_s:
            break
        link = data[0]
        if kind == "toggle":
            up[link] = not up[link]
            if not up[link] and link in busy:  # a cut transfer: its bytes are spent, the chunk is not there
                to, c, t0, _ = busy.pop(link)
                link_bytes[link] += (now - t0) * rate / efficiency
                pulling[to].discard(c)
                for other in neighbours[to]:
                    start(other, now)
            if up[link]:
                ready_at[link] = now + reconnect_s
                start(link, now)
        elif kind == "ready":
            start(link, now)
        elif kind == "done":
            held = busy.get(link)
            if held is None or held[3] != data[1]:
                continue  # cancelled by a toggle
            to, c, t0, _ = busy.pop(link)
            link_bytes[link] += chunk_sizes[c] / efficiency
            link_payload[link] += chunk_sizes[c]
            holds[to].add(c)
            pulling[to].discard(c)
            if to == sink and len(holds[sink]) == len(chunk_sizes):
                delivered = now
                break
            for other in neighbours[to]:
                start(other, now)
            start(link, now)
    return Result(delivered, link_bytes, sum(chunk_sizes), link_payload)


def _end_to_end(chunk_sizes, links, schedules, rate, reconnect_s, horizon_s) -> Result:
    """Routers only: the path is up when every link is; a chunk cut mid-way is sent again."""
    toggles = sorted({t for s in schedules.values() for t in s})

    def path_up(t: float) -> bool:
        return all(sum(1 for x in schedules[link] if x <= t) % 2 == 0 for link in links)

    # Intervals during which the whole path is up, less the reconnect at each start.
    bounds = [0.0] + toggles + [horizon_s]
    intervals = []
    for lo, hi in zip(bounds, bounds[1:], strict=False):
        if hi > lo and path_up((lo + hi) / 2):
            if intervals and abs(intervals[-1][1] - lo) < 1e-9:
                intervals[-1][1] = hi
            else:
                intervals.append([lo, hi])
    sent = 0.0
    c, t_chunk = 0, 0.0
    for k, (lo, hi) in enumerate(intervals):
        t = lo + (reconnect_s if k or lo > 0 else 0.0)
        while c < len(chunk_sizes) and t + chunk_sizes[c] / rate <= hi:
            t += chunk_sizes[c] / rate
            sent += chunk_sizes[c]
            c += 1
            t_chunk = t
        if c == len(chunk_sizes):
            payload = sum(chunk_sizes)
            return Result(t_chunk, {link: sent for link in links}, payload, {link: payload for link in links})
        sent += max(0.0, hi - t) * rate  # the cut chunk
    return Result(None, {link: sent for link in links}, sum(chunk_sizes), {})


def chain_links(relays: int) -> list[tuple[int, int]]:
    """Explorer 0 - relay 1 - ... - relay N - Inspector N+1."""
    return [(k, k + 1) for k in range(relays + 1)]


def random_mesh(n_nodes: int, seed: int, length_m: float = 400.0, width_m: float = 60.0, radius_m: float = 90.0):
    """Robots and relays scattered along a drift (a long thin box), linked when within radio
    `radius_m` of each other; re-drawn until node 0 (Explorer) and the last (Inspector) are
    connected. Node 0 sits at one end, the Inspector at the other. Returns the links."""
    rng = random.Random(seed)
    while True:
        xy = [(0.0, width_m / 2)] + [(rng.uniform(0, length_m), rng.uniform(0, width_m)) for _ in range(n_nodes - 2)]
        xy.append((length_m, width_m / 2))
        links = [
            (i, j)
            for i in range(n_nodes)
            for j in range(i + 1, n_nodes)
            if (xy[i][0] - xy[j][0]) ** 2 + (xy[i][1] - xy[j][1]) ** 2 <= radius_m**2
        ]
        seen, todo = {0}, [0]
        while todo:
            n = todo.pop()
            for a, b in links:
                for x, y in ((a, b), (b, a)):
                    if x == n and y not in seen:
                        seen.add(y)
                        todo.append(y)
        if n_nodes - 1 in seen:
            return links

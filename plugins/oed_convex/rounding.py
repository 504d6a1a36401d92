"""Rounding a relaxed design to N sensors: Pukelsheim & Rieder's efficient apportionment, the assignment of
sensors to the points, and the exchange polish on the grid (steepest descent over single-sensor moves)."""

from __future__ import annotations

import math

import numpy as np

from oed_convex.setting import SUPPORT_TOL


def efficient_rounding(w: np.ndarray, n: int, cap: int | None = None) -> np.ndarray:
    """Integer counts (sum n) from weights w (sum n): Pukelsheim & Rieder (1992), Biometrika 79, 763-770.

    On the support S (w_k > 1e-3 n, l points): n_k = ceil((n - l/2) w_k / n),
    then decrease where (n_k - 1)/w_k is largest or increase where n_k/w_k is
    smallest until the sum is n. With a cap, excess counts move to the point
    with the smallest n_k/w_k that has room (beyond the support, by weight).
    """
    w = np.asarray(w, float)
    order = np.argsort(-w, kind="stable")
    support = order[w[order] > SUPPORT_TOL * n]
    if support.size == 0:
        support = order[:1]
    share = w[support] / w[support].sum()
    counts = np.maximum(np.ceil((n - support.size / 2) * share), 0).astype(int)
    while counts.sum() > n:  # ties (e.g. all n_k = 1 when l > n): the point with the least weight gives
        live = np.flatnonzero(counts > 0)
        j = max(live, key=lambda i: ((counts[i] - 1) / share[i], counts[i] / share[i]))
        counts[j] -= 1
    while counts.sum() < n:
        counts[int(np.argmin(counts / share))] += 1
    out = np.zeros(w.size, int)
    out[support] = counts
    if cap is not None:
        extra = [i for i in order if out[i] == 0 and i not in set(support.tolist())]
        while np.any(out > cap):
            j = int(np.argmax(out - cap))
            out[j] -= 1
            room = [i for i in support if out[i] < cap]
            if room:
                target = min(room, key=lambda i: (out[i] / max(w[i], 1e-300), -w[i]))
            else:
                target = extra.pop(0)
                support = np.append(support, target)
            out[target] += 1
    return out


def assign(counts: np.ndarray, u: np.ndarray, prec: np.ndarray) -> np.ndarray:
    """Sensor j -> candidate index: the most precise sensors to the points with most weight per sensor."""
    slots = [(u[k] / c, k) for k in np.flatnonzero(counts) for c in [counts[k]] for _ in range(c)]
    slots.sort(key=lambda s: (-s[0], s[1]))
    idx = np.empty(len(prec), int)
    for (_, k), j in zip(slots, np.argsort(-prec, kind="stable")):
        idx[j] = k
    return idx


def exchange_polish(criterion, fims, prior, prec, idx, cap=None, max_moves=None):
    """Steepest descent over single-sensor moves (and swaps of unequal sensors) on the grid, with the
    criterion's batch values (`Criterion.values`)."""
    idx = np.array(idx)
    n, k = len(idx), len(fims)
    fim = prior + np.einsum("j,jab->ab", prec, fims[idx])
    value = float(criterion.values(fim[None])[0])
    hetero = not np.allclose(prec, prec[0])
    moves = 0
    for _ in range(max_moves or 100 * n):
        best, action = value, None
        counts = np.bincount(idx, minlength=k)
        for j in range(n):
            rest = fim - prec[j] * fims[idx[j]]
            vals = criterion.values(rest[None] + prec[j] * fims)
            if cap is not None:
                room = counts.copy()
                room[idx[j]] -= 1
                vals[room >= cap] = np.inf
            vals[idx[j]] = np.inf
            c = int(np.argmin(vals))
            if _better(vals[c], best):
                best, action = float(vals[c]), ("move", j, c)
        if hetero:
            for a in range(n):
                for b in range(a + 1, n):
                    if idx[a] == idx[b] or prec[a] == prec[b]:
                        continue
                    trial = fim + (prec[a] - prec[b]) * (fims[idx[b]] - fims[idx[a]])
                    v = float(criterion.values(trial[None])[0])
                    if _better(v, best):
                        best, action = v, ("swap", a, b)
        if action is None:
            break
        if action[0] == "move":
            idx[action[1]] = action[2]
        else:
            idx[action[1]], idx[action[2]] = idx[action[2]], idx[action[1]]
        fim = prior + np.einsum("j,jab->ab", prec, fims[idx])
        value = float(criterion.values(fim[None])[0])
        moves += 1
    return idx, moves


def _better(candidate: float, current: float) -> bool:
    if not math.isfinite(candidate):
        return False
    if not math.isfinite(current):
        return True
    return candidate < current - 1e-10 * max(1.0, abs(current))


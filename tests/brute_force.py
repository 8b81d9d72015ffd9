"""Brute-force references shared by the tests (every candidate enumerated: independent of the code tested)."""

import itertools

import numpy as np


def best_gear_sequence(c, s, dt, e_s, t_min, gear0=0):
    """min over every sequence of G gears of Σ c[g_k, k] + Σ_shifts (e_s + s[g_k, k]), shifts only after t_min."""
    G, n = len(c), len(c[0])
    best = (np.inf, None)
    for seq in itertools.product(range(G), repeat=n):
        g, t_in, cost = gear0, np.inf, 0.0
        for k in range(n):
            if seq[k] != g:
                if t_in < t_min - 1e-9:
                    cost = np.inf
                    break
                g, t_in = seq[k], 0.0
                cost += e_s + s[g][k]
            cost += c[g][k]
            t_in += dt[k]
        if cost < best[0]:
            best = (cost, seq)
    return best

#!/usr/bin/env python3
"""Rows of the round-17 tables: python3 table.py RUN_DIR... (each with final.json, selected.json)."""
import json, sys
for n in sys.argv[1:]:
    for k in ['final', 'selected']:
        try:
            d = json.load(open(f'{n}/{k}.json'))
        except FileNotFoundError:
            continue
        iv = d['intervals']
        f = lambda m: f"{d[m]:.1f} [{iv[m]['lo']:.1f}, {iv[m]['hi']:.1f}]"
        print(f"| {n} | {k} v{d['policy_version']} | {f('nc')} | {d['dac']:.1f} | {f('ttc')} | {f('goal')} | {d['off_road']:.1f} | {d['collision']:.1f} ({d['collision_at_fault']:.1f}) |")

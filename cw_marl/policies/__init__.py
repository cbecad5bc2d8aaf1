"""Policies the evaluators run: baselines, index rules, the planner, the exact optimum as a table, and the
battery-safe return-to-base rule (each acts on the batched core; :mod:`cw_marl.policies.base`)."""

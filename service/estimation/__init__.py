"""Estimation: from a cycle's measurement to the vertical tyre forces, the LTR, the
time to rollover and the warning level.

The estimator protocol (:mod:`.estimator`) and its inputs (:mod:`.inputs`); the
sliding mode observer (:mod:`.observer`, with the wheelbase preview and the spring
identification it uses); the baselines (:mod:`.ukf`, :mod:`.naive`); the LTR trend,
the time to rollover and the warning state machine (:mod:`.trend`, :mod:`.ttr`,
:mod:`.warning`). Nothing here reads the bus: the chain (:mod:`service.chain`) feeds it.
"""

"""Rerun review of flight logs: ``convert_log`` (MCAP -> .rrd with the built-in blueprint), ``RerunLiveView``
(batched live streaming in the same layout) and ``sitl-peg replay``. Entity layout: :mod:`sitl_peg.replay.layout`."""

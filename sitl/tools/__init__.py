"""Offline tools on top of the runtime and the bridges: model identification (fit),
manoeuvres, benchmarks, autopilot missions."""

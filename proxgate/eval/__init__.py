"""Campaigns: seeded scenes x algorithms, summaries, plots, sensor coverage."""

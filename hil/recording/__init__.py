"""Run recordings (run.mcap) and the live Foxglove view, shared by every command."""

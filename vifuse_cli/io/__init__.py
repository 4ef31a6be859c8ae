"""Readers and writers: recordings (MCAP, EuRoC/ASL, CSV), the Parquet dataset store, the rig."""

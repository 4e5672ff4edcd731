"""The FPID-APFM planner: pure, synchronous, no I/O and no clock."""

"""The fault study: the fault-injection bus, the hostile-node fuzzer, the stall torture."""

"""The simulated phantom: renderer, simulated CiA 402 drives, camera source."""

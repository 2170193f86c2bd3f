"""sim: the simulated Keck/NIRC2 vortex-coronagraph observatory."""

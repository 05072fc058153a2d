"""Pure navigation algorithms: grid maps, multi-robot path planning, trajectory optimisation, NMPC.

Imports numpy, casadi and ``fabcore.errors`` only: no zenoh, no asyncio, no plant.
The robot agent wires these to the bus; the benchmarks drive them directly.
"""

"""The MuJoCo plant: scene generation, simulation, rendering and its zenoh I/O."""

"""ESIM-style event simulator (docs/DESIGN.md): planar textured scenes, 6-DOF trajectories, IJRR output.

- `camera`: DAVIS 240C geometry (calib.txt's numbers), pixel rays, projection;
- `scenes`: the procedural "shapes" and "poster" textures;
- `trajectories`: rotation / translation / 6dof / static motions, speed rising;
- `render`: a homography per sample, bilinear texture sampling;
- `esim`: the per-pixel event model (thresholds, interpolated timestamps, refractory, noise);
- `simulate`: adaptive time steps, the loop, and the IJRR-layout writer.
"""

from pepnet.model.simulator.esim import EventModel
from pepnet.model.simulator.simulate import SimulationConfig, simulate, simulate_sequence, write_sequence

__all__ = ["EventModel", "SimulationConfig", "simulate", "simulate_sequence", "write_sequence"]

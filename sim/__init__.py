"""The MuJoCo off-road simulator: procedural worlds (:mod:`sim.terrain`), the four-wheeler
(:mod:`sim.vehicle`) and one vehicle driving on one world (:mod:`sim.env`)."""

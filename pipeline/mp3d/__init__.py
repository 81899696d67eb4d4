"""Matterport3D without the simulator: skyboxes and MatterSim-exact perspective views rendered in numpy."""

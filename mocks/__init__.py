"""The simulated rig: one physical world and wire-level servers for each device."""

"""Pure computation for delineate: features, models, geometry, planning, maps. No devices, no UI."""

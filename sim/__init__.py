"""roughlog simulator: roughness profiles, the moving-element vehicle-track model,
speed profiles, GPS synthesis and scenario files."""

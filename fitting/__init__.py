"""fitting: recover material parameters (eta, Fresnel bias/scale/power, ...) from images with optimistix."""

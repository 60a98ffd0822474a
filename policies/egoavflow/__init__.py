"""EgoAVFlow policy (paper section IV): robot policy, future 3D flow model, view policy, SVDD sampling."""

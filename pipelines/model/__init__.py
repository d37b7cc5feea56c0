"""The model: image backbone, depth net, stereo, splat, BEV nets, the CenterPoint head, phase-1 and phase-2 models."""

"""Fourier-optics simulator of the Keck I AO bench and the TRICK camera."""

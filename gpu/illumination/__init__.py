"""View-independent illumination: LAO, shadow volume, first-order scattering."""

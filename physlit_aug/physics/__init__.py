"""Pure physics: colour, spherical harmonics, BRDFs, geometry and shading.

Every function here is a formula with a reference and a known-answer test; nothing holds state.
"""

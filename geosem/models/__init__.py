"""Models: encoders, lifting, radial / vertical heads, planar blocks, GS-FG^2."""

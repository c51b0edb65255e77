"""Losses: base (VCE + InfoNCE), geometry, semantic and hard-negative terms."""

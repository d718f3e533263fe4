"""Stereo stage: rectification, disparity backends (SGBM, HSM) and disparity -> metric depth."""

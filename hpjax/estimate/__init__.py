"""Fine phase estimation, coarse detection, ID decoding, baselines and refinement."""

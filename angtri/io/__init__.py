"""Model files in and out: COLMAP (`colmap`) and nerfstudio (`nerfstudio`) <-> `angtri.scene.Scene`."""

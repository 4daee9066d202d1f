"""Figures from the MSDC-Net paper (He et al.), to print beside ours."""

__all__ = ["TABLE_1", "TABLE_1_VARIANTS", "INFERENCE_SECONDS"]

# Table 1: (features, matching) -> the Scene Flow test figures after 50 epochs of Scene Flow training, the
# parameters, and the time in seconds (the column says ms; its values are seconds; trained on 1080 Tis)
TABLE_1 = {
    ("single", "single"): {"bad_1": 28.7, "bad_3": 18.2, "bad_5": 16.4, "mae": 7.34, "rms": 24.8, "params": 4.4e6,
                           "time_s": 0.76},
    ("single", "multiscale"): {"bad_1": 14.9, "bad_3": 9.5, "bad_5": 8.1, "mae": 3.6, "rms": 17.9, "params": 4.4e6,
                               "time_s": 0.62},
    ("multiscale", "single"): {"bad_1": 15.8, "bad_3": 9.2, "bad_5": 7.4, "mae": 3.8, "rms": 16.2, "params": 4.6e6,
                               "time_s": 0.74},
    ("multiscale", "multiscale"): {"bad_1": 11.6, "bad_3": 8.7, "bad_5": 6.4, "mae": 1.6, "rms": 11.3,
                                   "params": 4.6e6, "time_s": 0.75},
}

# Table 1's rows in its order: our name of each variant (its run folder) -> (features, matching, the paper's words)
TABLE_1_VARIANTS = {
    "single2d_single3d": ("single", "single", "Single scale 2D and 3D conv"),
    "single2d_multiscale3d": ("single", "multiscale", "Single scale 2D conv w Multi-Scale Residual 3D conv"),
    "multiscale2d_single3d": ("multiscale", "single", "Single scale 3D conv w Multi-Scale Fusion 2D conv"),
    "multiscale2d_multiscale3d": ("multiscale", "multiscale", "MSDC-Net"),
}

# B=1 prediction times in seconds: MSDC-Net's on KITTI (Table 3) and Scene Flow (Table 1), PSMNet's on
# KITTI as Table 3 lists it
INFERENCE_SECONDS = {"MSDC-Net, KITTI 1248x384": 0.7, "MSDC-Net, Scene Flow 960x540": 0.75, "PSMNet, KITTI": 0.41}

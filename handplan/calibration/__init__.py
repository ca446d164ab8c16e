"""Sim-to-real calibration: fit the planar hand's parameters to real paths.

    from handplan.calibration.fit import calibrate, read_paths, split_paths, to_sim_frame
    data, mirrored = to_sim_frame(read_paths(["testpaths_cyl35_d_v0.pkl"]))
    train, held = split_paths(data, [5])
    result = calibrate(train, "cyl35", "blue", holdout=held, budget=200)
    result.hand                     # HandParams, usable wherever a preset is
    result.holdout                  # {"before": {100: mm, 400: mm}, "after": {...}}

`parameters` names what may move and within which bounds, `objective` scores
a hand by sim rollouts from real states (in a process pool), `fit` runs the
search and writes the hand file (`handplan calibrate`).
"""

"""Data layer: RUM file formats, handplan's .npz dataset, transitions and features.

    from handplan.data import load_any, Dataset
    ds = load_any("../shared/data/rum/validation/testpaths_cyl35_d_v0.pkl")
    ds.summary()["transitions"]
"""

from handplan.data.dataset import ACTION_MODES, FORMAT_VERSION, Dataset, load_any
from handplan.data.rum import (
    ClassifierData,
    RestrictedUnpickler,
    RumName,
    ValidationPaths,
    load_pickle,
    parse_rum_name,
    read_classifier_file,
    read_raw_episodes,
    read_validation_paths,
    split_hand,
    write_raw_episodes,
)
from handplan.data.transitions import (
    Episode,
    default_features,
    drop_nan_transitions,
    episode_starts,
    episode_to_transitions,
    fail_labels,
    initial_state_context,
    select_features,
)

__all__ = [
    "ACTION_MODES", "FORMAT_VERSION", "Dataset", "load_any",
    "ClassifierData", "RestrictedUnpickler", "RumName", "ValidationPaths", "load_pickle",
    "parse_rum_name", "read_classifier_file", "read_raw_episodes", "read_validation_paths",
    "split_hand", "write_raw_episodes",
    "Episode", "default_features", "drop_nan_transitions", "episode_starts",
    "episode_to_transitions", "fail_labels", "initial_state_context", "select_features",
]

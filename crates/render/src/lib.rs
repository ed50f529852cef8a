//! Rendering augmentation (being written).

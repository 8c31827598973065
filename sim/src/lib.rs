//! Synthetic captures with ground truth (DESIGN §5): a scene of textured meshes, a 2-axis
//! scanner and an equirectangular camera riding a moving rig, written as a real capture folder.

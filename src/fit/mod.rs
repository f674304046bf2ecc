//! fit: parametric curves and models from the segmentation, in LPS mm (the plan stage never sees voxels).
pub mod markups;
pub mod spline;

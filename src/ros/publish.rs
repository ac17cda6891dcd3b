//! Publishing a bag's inputs and owas's outputs on DDS (`owas replay --publish`).

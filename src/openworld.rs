//! openworld

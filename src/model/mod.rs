//! EPGCN and PGCN.

//! Importers from the real datasets' on-disk formats into [`crate::data::Take`]s.

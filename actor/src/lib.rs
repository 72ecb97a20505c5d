//! Not built yet: see ARCHITECTURE.md for the role this crate will own (issue 5).

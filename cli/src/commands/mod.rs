pub mod bench;
pub mod scan;
pub mod step;

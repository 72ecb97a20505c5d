pub mod bench;
pub mod render;
pub mod scan;
pub mod scenarios;
pub mod step;

pub mod bench;
pub mod learner;
pub mod render;
pub mod scan;
pub mod scenarios;
pub mod service;
pub mod step;
pub mod train;

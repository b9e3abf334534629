pub mod env;
pub mod gpu;

pub mod gpu;
pub mod env;

//! Fitting: the training loop (fused engine or burn's autodiff, checkpoints), the optimisers
//! (WOA, GA, PSO) and the search of the task weights λ that uses them.

pub mod optim;
pub mod task_weights;
pub mod train;

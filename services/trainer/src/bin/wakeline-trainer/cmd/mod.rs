//! One file per subcommand: its clap struct and its `run`. `args` and `common` hold what several
//! share; `fingerprint`, `lag`, `rise` and `templates` run the research probes of `studies`.

pub mod args;
pub mod baselines;
pub mod benchmark;
pub mod calibrate;
pub mod common;
pub mod csv;
pub mod eval;
pub mod figures;
pub mod fingerprint;
pub mod fitness;
pub mod keygen;
pub mod lag;
pub mod passes;
pub mod plan;
pub mod pool;
pub mod publish;
pub mod report;
pub mod rise;
pub mod seqlen;
pub mod sign;
pub mod study;
pub mod table1;
pub mod templates;
pub mod train;
pub mod train_job;
pub mod weights;
pub mod worker;

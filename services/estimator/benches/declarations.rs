//! What declaring a robot costs the estimator's session as the fleet grows, each declaration
//! timed on its own, with no samples flowing (the cost of the declarations themselves, not of
//! sharing two cores with a loaded estimator: `e2e_latency` reports that).
//!
//!     cargo bench -p wakeline-estimator --bench declarations -- [--robots 4000] [--block 1000]
//!
//! Three sessions as in `e2e_latency` (the estimator's listens on 127.0.0.1, a robots' session
//! and a subscriber's connect to it): the estimator's subscribes to `wakeline/*/all/pressure`,
//! the subscriber's to `wakeline/*/estimate`. Robots join one at a time: the robots' session
//! declares the robot's pressure publisher, then the estimator's session declares what the
//! declarer thread declares for it ([`wakeline_estimator::routes::RobotKeys`]): its pressure key
//! expression and its estimate key expression, and in the `publishers` variant (what the service
//! did before) the bench declares an estimate publisher on the latter. For each block of `--block` robots it prints the mean µs per
//! robot of each declaration and their sum; the variants run one after the other on fresh
//! sessions, each twice, interleaved.

use std::time::{Duration, Instant};

use wakeline_common::ZenohArgs;
use wakeline_estimator::routes::RobotKeys;
use wakeline_schema::{Estimate, PressureSample, RobotId};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// Mean µs per robot of each declaration, per block.
struct Block {
    pressure_us: f64,
    estimate_us: f64,
    publisher_us: f64,
}

async fn run(robots: usize, block: usize, port: u16, publishers: bool) -> Vec<Block> {
    let ep = format!("tcp/127.0.0.1:{port}");
    let est = ZenohArgs::loopback(vec![ep.clone()], vec![])
        .open()
        .await
        .expect("listen");
    let fleet = ZenohArgs::loopback(vec![], vec![ep.clone()])
        .open_connected()
        .await
        .expect("connect");
    let sub = ZenohArgs::loopback(vec![], vec![ep])
        .open_connected()
        .await
        .expect("connect");
    let _est_sub = est
        .declare_subscriber("wakeline/*/all/pressure")
        .callback(|_| {})
        .await
        .expect("subscribe");
    let _sub = sub
        .declare_subscriber("wakeline/*/estimate")
        .callback(|_| {})
        .await
        .expect("subscribe");
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut keys = RobotKeys::new(robots);
    let mut robot_pubs = Vec::with_capacity(robots);
    let mut est_pubs = Vec::with_capacity(robots);
    let mut out = Vec::new();
    let (mut p, mut e, mut q) = (0.0, 0.0, 0.0);
    for k in 0..robots {
        let robot = RobotId::new(&format!("r{k}")).expect("robot id");
        robot_pubs.push(
            fleet
                .declare_publisher(robot.pressure())
                .encoding(wakeline_common::encoding::<PressureSample>())
                .wait()
                .expect("publisher"),
        );
        let (ke, t) = keys.declare(&est, &robot, &robot.pressure());
        let t0 = Instant::now();
        if let (Some(ke), true) = (ke, publishers) {
            // Kept: a dropped publisher is undeclared.
            est_pubs.push(
                est.declare_publisher(ke)
                    .encoding(wakeline_common::encoding::<Estimate>())
                    .congestion_control(CongestionControl::Block)
                    .wait()
                    .expect("estimate publisher"),
            );
        }
        p += t.pressure.as_secs_f64();
        e += t.estimate.as_secs_f64();
        q += t0.elapsed().as_secs_f64();
        if (k + 1) % block == 0 || k + 1 == robots {
            let n = ((k % block) + 1) as f64;
            out.push(Block {
                pressure_us: p / n * 1e6,
                estimate_us: e / n * 1e6,
                publisher_us: q / n * 1e6,
            });
            (p, e, q) = (0.0, 0.0, 0.0);
        }
    }
    drop((robot_pubs, est_pubs));
    for s in [est, fleet, sub] {
        let _ = s.close().await;
    }
    out
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let (mut robots, mut block) = (4000usize, 1000usize);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut num = |what: &str| -> usize {
            args.next()
                .and_then(|v| v.parse::<usize>().ok())
                .filter(|v| *v > 0)
                .unwrap_or_else(|| {
                    eprintln!("{what} takes a positive whole number");
                    std::process::exit(2)
                })
        };
        match a.as_str() {
            "--robots" => robots = num("--robots"),
            "--block" => block = num("--block"),
            "--bench" => {}
            other => {
                eprintln!("unknown argument {other:?}");
                std::process::exit(2)
            }
        }
    }
    let mut port = 29_400 + (std::process::id() % 400) as u16 * 10;
    let t0 = Instant::now();
    for round in 1..=2 {
        for publishers in [true, false] {
            port += 1;
            let blocks = run(robots, block, port, publishers).await;
            let name = if publishers {
                "key expressions + estimate publisher"
            } else {
                "key expressions only"
            };
            println!(
                "round {round}, {name}: µs per robot (pressure key, estimate key, publisher = sum)"
            );
            for (i, b) in blocks.iter().enumerate() {
                let from = i * block;
                let to = (from + block).min(robots);
                println!(
                    "  robots {from:>5}–{to:<5} {:>8.1} {:>8.1} {:>8.1} = {:>8.1}",
                    b.pressure_us,
                    b.estimate_us,
                    b.publisher_us,
                    b.pressure_us + b.estimate_us + b.publisher_us
                );
            }
        }
    }
    println!("({:.0} s in all)", t0.elapsed().as_secs_f64());
}

//! The firmware's frame code against the edge's decoder. `deploy/firmware/wakeline_all/
//! wakeline_frame.h` is what the sketch sends with; `deploy/firmware/host/frames.c` builds it for
//! the host. Its frames must be byte for byte the schema's reference encoding and decode, through
//! the edge's own stream decoder, to the values that went in. The AVR build itself
//! (`deploy/firmware/build`) runs when Debian's arduino-builder is installed (CI installs it).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use wakeline_edge::frame::FrameDecoder;
use wakeline_schema::serial::{encode_command, DeviceFrame, Hello, PromFrame, RawSample};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Compiles the host program; `None` (with a message) when there is no C compiler.
fn host_frames() -> Option<PathBuf> {
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("wakeline-firmware-frames");
    let src = repo().join("deploy/firmware/host/frames.c");
    let status = Command::new(&cc)
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-o"])
        .arg(&out)
        .arg(&src)
        .status();
    match status {
        Ok(s) if s.success() => Some(out),
        Ok(s) => panic!("{cc} failed on {} ({s})", src.display()),
        Err(e) => {
            eprintln!("SKIP: no C compiler ({cc}: {e}); the firmware's frames are not checked");
            None
        }
    }
}

/// One request line per frame; the program's answers, one line each.
fn run(prog: &Path, requests: &[String]) -> Vec<String> {
    let mut child = Command::new(prog)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the host frame program");
    let mut stdin = child.stdin.take().expect("stdin");
    let input = requests.join("\n") + "\n";
    let writer = std::thread::spawn(move || stdin.write_all(input.as_bytes()));
    let out = child.wait_with_output().expect("host frame program");
    writer.join().expect("writer").expect("write requests");
    assert!(out.status.success(), "host frame program: {}", out.status);
    let text = String::from_utf8(out.stdout).expect("utf-8");
    text.lines().map(str::to_string).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

/// The house's generator with a fixed seed: the cases are the same on every run.
struct Cases(wakeline_rng::Rng);
impl Cases {
    fn next(&mut self) -> u64 {
        self.0.next_u64()
    }
    /// A value of `bits` bits, often 0 or all ones: COBS's edge cases are zeros and runs.
    fn word(&mut self, bits: u32) -> u64 {
        let max = (1u64 << bits) - 1;
        match self.next() % 4 {
            0 => 0,
            1 => max,
            _ => self.next() & max,
        }
    }
}

fn frames() -> Vec<DeviceFrame> {
    let mut c = Cases(wakeline_rng::Rng::new(0x5EED_F12E));
    let mut out = vec![
        // Every byte zero but the type, and every byte 0xFF: the two COBS extremes.
        DeviceFrame::Sample(RawSample {
            counter: 0,
            micros: 0,
            d: vec![(0, 0); 8],
            laser_adc: 0,
            flags: 0,
        }),
        DeviceFrame::Sample(RawSample {
            counter: u16::MAX,
            micros: u32::MAX,
            d: vec![(0xFF_FFFF, 0xFF_FFFF); 8],
            laser_adc: u16::MAX,
            flags: u8::MAX,
        }),
        DeviceFrame::Hello(Hello {
            firmware_version: 1,
            sensors: 3,
            osr: 4096,
            period_us: 20_000,
        }),
    ];
    for _ in 0..400 {
        let f = match c.next() % 3 {
            0 => {
                let n = (c.next() % 9) as usize;
                DeviceFrame::Sample(RawSample {
                    counter: c.word(16) as u16,
                    micros: c.word(32) as u32,
                    d: (0..n)
                        .map(|_| (c.word(24) as u32, c.word(24) as u32))
                        .collect(),
                    laser_adc: c.word(16) as u16,
                    flags: c.word(8) as u8,
                })
            }
            1 => DeviceFrame::Prom(PromFrame {
                sensor: c.word(8) as u8,
                words: std::array::from_fn(|_| c.word(16) as u16),
            }),
            _ => DeviceFrame::Hello(Hello {
                firmware_version: c.word(16) as u16,
                sensors: c.word(8) as u8,
                osr: c.word(16) as u16,
                period_us: c.word(32) as u32,
            }),
        };
        out.push(f);
    }
    out
}

fn request(f: &DeviceFrame) -> String {
    match f {
        DeviceFrame::Sample(s) => {
            let mut r = format!("S {} {} {}", s.counter, s.micros, s.d.len());
            for (d1, d2) in &s.d {
                r += &format!(" {d1} {d2}");
            }
            r + &format!(" {} {}", s.laser_adc, s.flags)
        }
        DeviceFrame::Prom(p) => {
            let w: Vec<String> = p.words.iter().map(u16::to_string).collect();
            format!("P {} {}", p.sensor, w.join(" "))
        }
        DeviceFrame::Hello(h) => format!(
            "H {} {} {} {}",
            h.firmware_version, h.sensors, h.osr, h.period_us
        ),
        DeviceFrame::Trial(_) => unreachable!("the firmware sends no trial markers"),
    }
}

#[test]
fn firmware_frames_are_the_edges_frames() {
    let Some(prog) = host_frames() else { return };
    let frames = frames();
    let requests: Vec<String> = frames.iter().map(request).collect();
    let answers = run(&prog, &requests);
    assert_eq!(answers.len(), frames.len());
    let mut stream = Vec::new();
    for (f, hex) in frames.iter().zip(&answers) {
        let bytes = unhex(hex);
        assert_eq!(bytes, f.encode(), "the firmware's bytes for {f:?}");
        stream.extend_from_slice(&bytes);
    }
    // The whole stream through the edge's decoder, in uneven chunks as a serial port delivers it.
    let mut dec = FrameDecoder::new();
    let mut got = Vec::new();
    for chunk in stream.chunks(7) {
        dec.push(chunk, |r| got.push(r.expect("a frame the firmware wrote")));
    }
    assert_eq!(got, frames);
    assert_eq!(dec.counters.corrupt(), 0);
}

#[test]
fn firmware_reads_the_edges_commands_and_refuses_others() {
    let Some(prog) = host_frames() else { return };
    let good = encode_command(0x10);
    let chunk = |b: &[u8]| -> String {
        let body = b.strip_suffix(&[0]).unwrap_or(b);
        format!(
            "C {}",
            body.iter().map(|x| format!("{x:02x}")).collect::<String>()
        )
    };
    let mut bad_crc = good.clone();
    bad_crc[1] ^= 0x01;
    let requests = vec![
        chunk(&good),
        chunk(&encode_command(0x22)),
        chunk(&bad_crc),
        chunk(&good[..good.len() - 2]), // cut short
        "C ".to_string(),               // empty
        "C 06ffffffff".to_string(),     // a COBS code longer than the chunk
        "C 04aabbccdd".to_string(),     // four body bytes: not a command
    ];
    let answers = run(&prog, &requests);
    assert_eq!(answers, ["16", "34", "-1", "-1", "-1", "-1", "-1"]);
}

#[test]
fn firmware_compiles_for_the_uno() {
    if Command::new("arduino-builder")
        .arg("-version")
        .output()
        .is_err()
    {
        eprintln!(
            "SKIP: arduino-builder is not installed (apt-get install arduino-builder \
             arduino-core-avr); the sketch is not compiled"
        );
        return;
    }
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("wakeline-firmware-uno");
    let run = Command::new(repo().join("deploy/firmware/build"))
        .arg("--out")
        .arg(&out)
        .output()
        .expect("deploy/firmware/build");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "deploy/firmware/build failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    println!("{stdout}");
    // The size report, and a flash image that fits the Uno (32 256 bytes for the sketch).
    let used: u64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("Sketch uses "))
        .and_then(|l| l.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("a 'Sketch uses N bytes' line");
    assert!(used > 1000 && used <= 32_256, "flash use {used} bytes");
    assert!(out.join("wakeline_all.ino.hex").is_file());
}

//! A formation's spec: which robot follows which, and how far behind. Read from a JSON or JSON5
//! file or from `wakeline/formation/<name>/spec`, and refused unless it is a forest of columns
//! (every follower once, no cycle, a head at the end of every chain).

use std::collections::BTreeMap;
use std::path::Path;

use wakeline_schema::keys::validate_name;
use wakeline_schema::{FormationLink, FormationSpec, RobotId};

#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("reading {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("parsing {path}: {reason}")]
    Parse { path: String, reason: String },
    #[error("invalid formation spec: {0}")]
    Invalid(String),
}

/// A validated spec with each robot's chain to its head.
#[derive(Debug, Clone, PartialEq)]
pub struct Formation {
    pub spec: FormationSpec,
    /// follower → its link.
    by_follower: BTreeMap<String, FormationLink>,
}

/// The `links` of a spec file (the name may come from the file or the command line).
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct SpecFile {
    name: String,
    links: Vec<LinkFile>,
}

#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct LinkFile {
    follower: String,
    leader: String,
    y_mm: f32,
}

impl Formation {
    /// Reads a JSON or JSON5 spec file.
    pub fn read(path: &Path) -> Result<Self, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|source| SpecError::Read {
            path: path.display().to_string(),
            source,
        })?;
        let f: SpecFile = json5::from_str(&text).map_err(|e| SpecError::Parse {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::new(FormationSpec {
            name: f.name,
            links: f
                .links
                .into_iter()
                .map(|l| FormationLink {
                    follower: l.follower,
                    leader: l.leader,
                    y_mm: l.y_mm,
                })
                .collect(),
        })
    }

    /// A column: `robots[i + 1]` follows `robots[i]`, `y_mm` behind it.
    pub fn column(name: &str, robots: &[RobotId], y_mm: f32) -> Result<Self, SpecError> {
        Self::new(FormationSpec {
            name: name.to_owned(),
            links: robots
                .windows(2)
                .map(|w| FormationLink {
                    follower: w[1].to_string(),
                    leader: w[0].to_string(),
                    y_mm,
                })
                .collect(),
        })
    }

    /// Validates a spec.
    pub fn new(spec: FormationSpec) -> Result<Self, SpecError> {
        let bad = |m: String| Err(SpecError::Invalid(m));
        validate_name("formation name", &spec.name)
            .map_err(|e| SpecError::Invalid(e.to_string()))?;
        if spec.links.is_empty() || spec.links.len() > 64 {
            return bad(format!("{} links: need 1 to 64", spec.links.len()));
        }
        let mut by_follower = BTreeMap::new();
        for l in &spec.links {
            for r in [&l.follower, &l.leader] {
                RobotId::new(r).map_err(|e| SpecError::Invalid(e.to_string()))?;
            }
            if l.follower == l.leader {
                return bad(format!("{} follows itself", l.follower));
            }
            if !(l.y_mm.is_finite() && (150.0..=600.0).contains(&l.y_mm)) {
                return bad(format!(
                    "{} behind {}: y = {} mm, must be in [150, 600] (the model's range is 250–300)",
                    l.follower, l.leader, l.y_mm
                ));
            }
            if by_follower.insert(l.follower.clone(), l.clone()).is_some() {
                return bad(format!("{} follows two robots", l.follower));
            }
        }
        let f = Self { spec, by_follower };
        for l in &f.spec.links {
            f.chain(&l.follower)?;
        }
        Ok(f)
    }

    /// The links from `robot` up to its head, nearest first.
    pub fn chain(&self, robot: &str) -> Result<Vec<&FormationLink>, SpecError> {
        let mut out = Vec::new();
        let mut r = robot;
        while let Some(l) = self.by_follower.get(r) {
            if out.len() > self.by_follower.len() {
                return Err(SpecError::Invalid(format!(
                    "{robot}'s leaders form a cycle"
                )));
            }
            out.push(l);
            r = &l.leader;
        }
        Ok(out)
    }

    pub fn links(&self) -> &[FormationLink] {
        &self.spec.links
    }

    /// Every robot, heads first, then in the order of their depth in the column.
    pub fn robots(&self) -> Vec<String> {
        let mut all: Vec<(usize, String)> = Vec::new();
        let mut seen = std::collections::BTreeSet::new();
        for l in &self.spec.links {
            for r in [&l.leader, &l.follower] {
                if seen.insert(r.clone()) {
                    all.push((self.chain(r).map(|c| c.len()).unwrap_or(0), r.clone()));
                }
            }
        }
        all.sort_by_key(|(d, _)| *d);
        all.into_iter().map(|(_, r)| r).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn link(f: &str, l: &str) -> FormationLink {
        FormationLink {
            follower: f.into(),
            leader: l.into(),
            y_mm: 250.0,
        }
    }

    #[test]
    fn a_column_chains_to_its_head_and_bad_specs_are_refused() {
        let ok = Formation::new(FormationSpec {
            name: "c".into(),
            links: vec![link("f2", "f1"), link("f1", "lead")],
        })
        .expect("valid");
        assert_eq!(ok.robots(), vec!["lead", "f1", "f2"]);
        assert_eq!(ok.chain("f2").expect("chain").len(), 2);
        assert_eq!(ok.chain("lead").expect("chain").len(), 0);
        let spec = |links| FormationSpec {
            name: "c".into(),
            links,
        };
        for (why, s) in [
            ("cycle", spec(vec![link("a", "b"), link("b", "a")])),
            ("itself", spec(vec![link("a", "a")])),
            ("twice", spec(vec![link("a", "b"), link("a", "c")])),
            ("name", spec(vec![link("A", "b")])),
            ("empty", spec(vec![])),
        ] {
            assert!(Formation::new(s).is_err(), "{why} accepted");
        }
        let mut far = link("a", "b");
        far.y_mm = f32::NAN;
        assert!(Formation::new(spec(vec![far])).is_err());
        let mut bad_name = spec(vec![link("a", "b")]);
        bad_name.name = "a/b".into();
        assert!(Formation::new(bad_name).is_err());
    }

    #[test]
    fn a_json5_file_reads() {
        let dir = std::env::temp_dir().join(format!("wakeline-spec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        let p = dir.join("column.json5");
        std::fs::write(
            &p,
            "// a column of three\n{ name: 'column', links: [\n {follower: 'f1', leader: 'lead', y_mm: 250},\n {follower: 'f2', leader: 'f1', y_mm: 300,},\n] }\n",
        )
        .expect("write");
        let f = Formation::read(&p).expect("reads");
        assert_eq!(f.links().len(), 2);
        std::fs::write(&p, "{ name: 'column', links: [], extra: 1 }").expect("write");
        assert!(Formation::read(&p).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

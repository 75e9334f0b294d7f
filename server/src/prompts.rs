//! Prompt templates: plain files in `prompts/`, built in at compile time and overridable from
//! a directory at start-up. Placeholders are `{{name}}`; a template's version is the hash of
//! its text and enters the model cache key, so editing a prompt never reuses stale answers.
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone, PartialEq)]
pub struct Template {
    pub name: &'static str,
    pub text: String,
}

/// A rendered piece: literal text, or a slot where the caller inserts images.
#[derive(Debug, Clone, PartialEq)]
pub enum Piece {
    Text(String),
    Slot(&'static str),
}

impl Template {
    /// Fills text placeholders from `vars`; placeholders named in `slots` split the output.
    pub fn render(
        &self,
        vars: &BTreeMap<&'static str, String>,
        slots: &[&'static str],
    ) -> Result<Vec<Piece>, String> {
        let mut out = Vec::new();
        let mut text = String::new();
        let mut rest = self.text.as_str();
        while let Some(start) = rest.find("{{") {
            text.push_str(&rest[..start]);
            let after = &rest[start + 2..];
            let end = after
                .find("}}")
                .ok_or_else(|| format!("{}: unclosed placeholder", self.name))?;
            let key = after[..end].trim();
            if let Some(slot) = slots.iter().find(|s| **s == key) {
                if !text.is_empty() {
                    out.push(Piece::Text(std::mem::take(&mut text)));
                }
                out.push(Piece::Slot(slot));
            } else if let Some(v) = vars.get(key) {
                text.push_str(v);
            } else {
                return Err(format!("{}: unknown placeholder {{{{{key}}}}}", self.name));
            }
            rest = &after[end + 2..];
        }
        text.push_str(rest);
        if !text.is_empty() {
            out.push(Piece::Text(text));
        }
        Ok(out)
    }

    fn placeholders(&self) -> Vec<String> {
        let mut names = Vec::new();
        let mut rest = self.text.as_str();
        while let Some(start) = rest.find("{{") {
            let after = &rest[start + 2..];
            match after.find("}}") {
                Some(end) => {
                    names.push(after[..end].trim().to_string());
                    rest = &after[end + 2..];
                }
                None => break,
            }
        }
        names
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct PromptSet {
    pub language_system: Template,
    pub language_user: Template,
    pub vision_system: Template,
    pub vision_user: Template,
    pub repair: Template,
    /// The Vision Action asked again when its box gives a target that means no progress.
    pub vision_retry: Template,
}

/// (file name, built-in text, placeholders it may use)
const FILES: [(&str, &str, &[&str]); 6] = [
    (
        "language_action.system.txt",
        include_str!("../../prompts/language_action.system.txt"),
        &[],
    ),
    (
        "language_action.user.txt",
        include_str!("../../prompts/language_action.user.txt"),
        &[
            "instruction",
            "history",
            "waypoints",
            "directions",
            "headings",
            "actions",
            "views",
            "no_progress",
        ],
    ),
    (
        "vision_action.system.txt",
        include_str!("../../prompts/vision_action.system.txt"),
        &["box_format"],
    ),
    (
        "vision_action.user.txt",
        include_str!("../../prompts/vision_action.user.txt"),
        &[
            "instruction",
            "progress",
            "direction",
            "heading",
            "image_size",
            "visited_targets",
            "image",
        ],
    ),
    (
        "repair.txt",
        include_str!("../../prompts/repair.txt"),
        &["error"],
    ),
    (
        "vision_action.retry.txt",
        include_str!("../../prompts/vision_action.retry.txt"),
        &["reason", "min_progress"],
    ),
];

fn short_hash(parts: &[&str]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update((p.len() as u64).to_le_bytes());
        h.update(p.as_bytes());
    }
    hex::encode(&h.finalize()[..6])
}

impl PromptSet {
    pub fn builtin() -> Self {
        // The built-in texts are checked by the tests; loading them cannot fail.
        let t = |i: usize| Template {
            name: FILES[i].0,
            text: FILES[i].1.to_string(),
        };
        Self {
            language_system: t(0),
            language_user: t(1),
            vision_system: t(2),
            vision_user: t(3),
            repair: t(4),
            vision_retry: t(5),
        }
    }

    /// The built-in set with any file present in `dir` replacing its built-in twin.
    pub fn load(dir: Option<&Path>) -> Result<Self, String> {
        let mut texts: Vec<String> = FILES.iter().map(|f| f.1.to_string()).collect();
        if let Some(dir) = dir {
            for (i, (name, _, _)) in FILES.iter().enumerate() {
                let path = dir.join(name);
                if path.exists() {
                    texts[i] = std::fs::read_to_string(&path)
                        .map_err(|e| format!("{}: {e}", path.display()))?;
                }
            }
        }
        for (i, (name, _, allowed)) in FILES.iter().enumerate() {
            let t = Template {
                name,
                text: texts[i].clone(),
            };
            for p in t.placeholders() {
                if !allowed.contains(&p.as_str()) {
                    return Err(format!(
                        "{name}: unknown placeholder {{{{{p}}}}}; allowed: {}",
                        allowed.join(", ")
                    ));
                }
            }
        }
        let mut it = texts
            .into_iter()
            .zip(FILES.iter())
            .map(|(text, f)| Template { name: f.0, text });
        let mut next = || {
            it.next()
                .ok_or_else(|| "prompt set is incomplete".to_string())
        };
        Ok(Self {
            language_system: next()?,
            language_user: next()?,
            vision_system: next()?,
            vision_user: next()?,
            repair: next()?,
            vision_retry: next()?,
        })
    }

    pub fn language_version(&self) -> String {
        short_hash(&[
            &self.language_system.text,
            &self.language_user.text,
            &self.repair.text,
        ])
    }

    pub fn vision_version(&self) -> String {
        short_hash(&[
            &self.vision_system.text,
            &self.vision_user.text,
            &self.repair.text,
            &self.vision_retry.text,
        ])
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn builtin_set_loads_and_overrides_change_the_version() {
        let builtin = PromptSet::load(None).unwrap();
        assert_eq!(builtin, PromptSet::builtin());
        let dir = std::env::temp_dir().join(format!("lavira-prompts-{}", uuid::Uuid::new_v4()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("repair.txt"), "Fix it: {{error}}").unwrap();
        let over = PromptSet::load(Some(&dir)).unwrap();
        assert_eq!(over.repair.text, "Fix it: {{error}}");
        assert_ne!(over.language_version(), builtin.language_version());
        std::fs::write(dir.join("repair.txt"), "Fix it: {{oops}}").unwrap();
        assert!(PromptSet::load(Some(&dir)).unwrap_err().contains("oops"));
    }

    #[test]
    fn slots_split_the_text() {
        let t = Template {
            name: "t",
            text: "a {{x}} b {{img}} c".into(),
        };
        let vars = BTreeMap::from([("x", "1".to_string())]);
        let pieces = t.render(&vars, &["img"]).unwrap();
        assert_eq!(
            pieces,
            vec![
                Piece::Text("a 1 b ".into()),
                Piece::Slot("img"),
                Piece::Text(" c".into())
            ]
        );
        assert!(t.render(&BTreeMap::new(), &["img"]).is_err());
    }
}

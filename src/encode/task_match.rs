//! Which known task a task text asks for, and a refusal when it asks for none of them.
//!
//! A model only knows the tasks it was trained on (the keys of `ModelConfig::tasks`). Any other
//! text still yields a confident forecast (the built-in encoder maps unknown words to one unknown
//! token; CLIP encodes anything), so callers match the text first and condition the model on the
//! matched known task, or refuse.
//!
//! - Built-in encoder: the Dice overlap `2 |T ∩ Q| / (|T| + |Q|)` of the known task's words `T`
//!   and the request's words the encoder knows `Q` (split as [`super::builtin::words`] does).
//!   Words outside the vocabulary ("the", "please", "ПОЛИТЬ") are left out of `Q`: the encoder
//!   cannot tell them apart, so they neither help nor hurt. "pour the kettle" scores 1 for "pour
//!   kettle"; a text naming only the object ("kettle") or only the action ("pour") scores 0.67
//!   and is refused at the default threshold even when one known task alone has that word: the
//!   verb decides the motion, and the refusal names the tasks to choose from. Known tasks with
//!   equal scores are ordered by where their words occur in the text ("pour the kettle into the
//!   mug" is "pour kettle", not "pour mug"), then by name.
//! - CLIP: the cosine similarity of the request's and each known task's text feature (the
//!   last real token's feature, CLIP's end-of-text token, which its training pools into the
//!   sentence embedding), clamped at 0.
//!
//! Scores lie in [0, 1]; an exact known task scores 1. A text whose best score is below the
//! threshold is refused ([`TaskMatchError::Unknown`]).

use super::builtin::words;
use super::{TextEncoder, TextSpec};
use crate::ros::printable;
use std::collections::BTreeSet;

/// Default threshold of the built-in encoder's word overlap: a known task's words with at most one
/// extra known word (0.8 for two-word tasks) pass; half a task (0.67) does not.
pub const BUILTIN_THRESHOLD: f64 = 0.75;
/// Default threshold of CLIP's cosine similarity, as the retrieval database's text threshold:
/// CLIP's text features are anisotropic (unrelated short texts still score well above 0), so
/// only near paraphrases should pass. Not calibrated on the real weights (none are available
/// offline); set it per model with `task_match_threshold` / `--task-threshold`.
pub const CLIP_THRESHOLD: f64 = 0.9;
/// How many nearest known tasks a match or a refusal names.
pub const NEAREST: usize = 3;
/// Longest excerpt of a request's text an error message shows.
const SHOWN_CHARS: usize = 80;

/// A known task with its match score.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Scored {
    /// The known task's text.
    pub task: String,
    /// Its score in [0, 1].
    pub score: f64,
}

/// The known task a text matched.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskMatch {
    /// The text as given.
    pub text: String,
    /// The best-matching known task.
    pub task: String,
    /// Its score in [0, 1].
    pub score: f64,
    /// The nearest known tasks, best first (the match among them).
    pub nearest: Vec<Scored>,
}

/// Why a task text has no known task.
#[derive(Debug, thiserror::Error)]
pub enum TaskMatchError {
    /// No known task scores at least the threshold.
    #[error(
        "task '{}' is not one the model knows (best score {best:.2}, threshold {threshold:.2}); {}",
        printable(text, SHOWN_CHARS),
        describe_nearest(nearest, known)
    )]
    Unknown {
        /// The text as given.
        text: String,
        /// The best score.
        best: f64,
        /// The threshold it missed.
        threshold: f64,
        /// The nearest known tasks, best first.
        nearest: Vec<Scored>,
        /// Every known task.
        known: Vec<String>,
    },
    /// The text has nothing but white space.
    #[error("the task text is empty")]
    Empty,
    /// The model records no training tasks.
    #[error(
        "the model records no training tasks to match '{}' against",
        printable(text, SHOWN_CHARS)
    )]
    NoTasks {
        /// The text as given.
        text: String,
    },
    /// A threshold outside [0, 1].
    #[error("task match threshold {0} is not in [0, 1]")]
    BadThreshold(f64),
    /// The text encoder failed.
    #[error("cannot encode task texts: {0}")]
    Encode(#[from] candle_core::Error),
}

fn describe_nearest(nearest: &[Scored], known: &[String]) -> String {
    let quoted = |t: &str| format!("'{}'", printable(t, SHOWN_CHARS));
    if nearest.iter().all(|s| s.score <= 0.0) {
        const SHOWN: usize = 12;
        let mut list: Vec<String> = known.iter().take(SHOWN).map(|t| quoted(t)).collect();
        if known.len() > SHOWN {
            list.push(format!("and {} more", known.len() - SHOWN));
        }
        return format!(
            "it shares nothing with any known task; the known tasks: {}",
            list.join(", ")
        );
    }
    let list: Vec<String> = nearest
        .iter()
        .map(|s| format!("{} ({:.2})", quoted(&s.task), s.score))
        .collect();
    format!("nearest known tasks: {}", list.join(", "))
}

/// What the known tasks are compared by.
enum Keys {
    /// Built-in encoder: its vocabulary and each task's words.
    Words {
        vocab: BTreeSet<String>,
        tasks: Vec<BTreeSet<String>>,
    },
    /// CLIP: each task's unit-length feature.
    Features { tasks: Vec<Vec<f32>> },
}

/// Matches task texts against a model's known tasks (see the module doc).
pub struct TaskMatcher {
    tasks: Vec<String>,
    keys: Keys,
    threshold: f64,
}

impl TaskMatcher {
    /// The default threshold for a text encoder.
    pub fn default_threshold(spec: &TextSpec) -> f64 {
        match spec {
            TextSpec::Builtin { .. } => BUILTIN_THRESHOLD,
            TextSpec::Clip { .. } => CLIP_THRESHOLD,
        }
    }

    /// A matcher for the known `tasks` of a model whose text encoder is `encoder` (described by
    /// `spec`); `threshold` None is the encoder's default. CLIP's task features are computed here,
    /// once.
    pub fn new<'a>(
        tasks: impl IntoIterator<Item = &'a str>,
        spec: &TextSpec,
        encoder: &dyn TextEncoder,
        threshold: Option<f64>,
    ) -> Result<TaskMatcher, TaskMatchError> {
        let threshold = threshold.unwrap_or_else(|| Self::default_threshold(spec));
        if !(0.0..=1.0).contains(&threshold) {
            return Err(TaskMatchError::BadThreshold(threshold));
        }
        let tasks: Vec<String> = tasks.into_iter().map(str::to_string).collect();
        let keys = match spec {
            TextSpec::Builtin { vocab, .. } => Keys::Words {
                vocab: vocab.iter().cloned().collect(),
                tasks: tasks
                    .iter()
                    .map(|t| words(t).into_iter().collect())
                    .collect(),
            },
            TextSpec::Clip { .. } => {
                let refs: Vec<&str> = tasks.iter().map(String::as_str).collect();
                Keys::Features {
                    tasks: if refs.is_empty() {
                        Vec::new()
                    } else {
                        unit_features(encoder, &refs)?
                    },
                }
            }
        };
        Ok(TaskMatcher {
            tasks,
            keys,
            threshold,
        })
    }

    /// A matcher for `model`'s training tasks and text encoder.
    pub fn for_model(
        model: &crate::model::SightModel,
        threshold: Option<f64>,
    ) -> Result<TaskMatcher, TaskMatchError> {
        Self::new(
            model.cfg.tasks.keys().map(String::as_str),
            &model.cfg.encoders.text,
            &*model.text,
            threshold,
        )
    }

    /// The score a match needs.
    pub fn threshold(&self) -> f64 {
        self.threshold
    }

    /// The known tasks.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// Every known task with its score for `text`, best first. `encoder` must be the one the
    /// matcher was made with (CLIP encodes the text; the built-in encoder needs only its words).
    pub fn scores(
        &self,
        encoder: &dyn TextEncoder,
        text: &str,
    ) -> Result<Vec<Scored>, TaskMatchError> {
        // (score, tie-break key: where the task's words occur in the text, task index)
        let mut ranked: Vec<(f64, Vec<usize>, usize)> = match &self.keys {
            Keys::Words { vocab, tasks } => {
                let q = words(text);
                let known: BTreeSet<&str> = q
                    .iter()
                    .map(String::as_str)
                    .filter(|w| vocab.contains(*w))
                    .collect();
                tasks
                    .iter()
                    .enumerate()
                    .map(|(i, t)| {
                        let hit = t.iter().filter(|w| known.contains(w.as_str())).count();
                        let score = if hit == 0 {
                            0.0
                        } else {
                            2.0 * hit as f64 / (t.len() + known.len()) as f64
                        };
                        let mut at: Vec<usize> = t
                            .iter()
                            .filter_map(|w| q.iter().position(|x| x == w))
                            .collect();
                        at.sort_unstable();
                        (score, at, i)
                    })
                    .collect()
            }
            Keys::Features { tasks } => {
                let q = unit_features(encoder, &[text])?.remove(0);
                tasks
                    .iter()
                    .enumerate()
                    .map(|(i, t)| {
                        let cos: f32 = t.iter().zip(&q).map(|(a, b)| a * b).sum();
                        // Rounding can put an exact match a hair above 1.
                        ((cos as f64).clamp(0.0, 1.0), Vec::new(), i)
                    })
                    .collect()
            }
        };
        ranked.sort_by(|a, b| {
            b.0.total_cmp(&a.0)
                .then_with(|| a.1.cmp(&b.1))
                .then_with(|| self.tasks[a.2].cmp(&self.tasks[b.2]))
        });
        Ok(ranked
            .into_iter()
            .map(|(score, _, i)| Scored {
                task: self.tasks[i].clone(),
                score,
            })
            .collect())
    }

    /// The known task `text` asks for, or a refusal naming the nearest ones when none scores at
    /// least the threshold.
    pub fn find(&self, encoder: &dyn TextEncoder, text: &str) -> Result<TaskMatch, TaskMatchError> {
        if text.trim().is_empty() {
            return Err(TaskMatchError::Empty);
        }
        let mut all = self.scores(encoder, text)?;
        let Some(best) = all.first().cloned() else {
            return Err(TaskMatchError::NoTasks { text: text.into() });
        };
        all.truncate(NEAREST);
        if best.score < self.threshold {
            let mut known = self.tasks.clone();
            known.sort();
            return Err(TaskMatchError::Unknown {
                text: text.into(),
                best: best.score,
                threshold: self.threshold,
                nearest: all,
                known,
            });
        }
        Ok(TaskMatch {
            text: text.into(),
            task: best.task,
            score: best.score,
            nearest: all,
        })
    }
}

/// Unit-length text features `(B, D)` as rows: the last real token's feature of each text (zeros
/// for a text with no tokens).
fn unit_features(
    encoder: &dyn TextEncoder,
    texts: &[&str],
) -> Result<Vec<Vec<f32>>, TaskMatchError> {
    let f = encoder.encode(texts)?;
    let tokens: Vec<Vec<Vec<f32>>> = f.tokens.to_dtype(candle_core::DType::F32)?.to_vec3()?;
    let mask: Vec<Vec<f32>> = f.mask.to_dtype(candle_core::DType::F32)?.to_vec2()?;
    Ok(tokens
        .into_iter()
        .zip(mask)
        .map(|(rows, m)| {
            let n = m.iter().filter(|x| **x > 0.5).count();
            let Some(last) = n.checked_sub(1).and_then(|k| rows.get(k)) else {
                return vec![0.0; rows.first().map_or(0, Vec::len)];
            };
            let norm = last.iter().map(|x| x * x).sum::<f32>().sqrt();
            if norm > 0.0 && norm.is_finite() {
                last.iter().map(|x| x / norm).collect()
            } else {
                vec![0.0; last.len()]
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encode::builtin::{BuiltinText, vocabulary};
    use candle_core::{DType, Device};
    use candle_nn::{VarBuilder, VarMap};

    /// The default model's eleven training tasks.
    const TASKS: [&str; 11] = [
        "bind stapler",
        "clamp pliers",
        "close laptop",
        "cut scissors",
        "fill mug",
        "open laptop",
        "pour bottle",
        "pour bucket",
        "pour kettle",
        "pour mug",
        "slice knife",
    ];

    fn matcher(threshold: Option<f64>) -> (TaskMatcher, BuiltinText) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let vocab = vocabulary(TASKS);
        let spec = TextSpec::Builtin {
            vocab: vocab.clone(),
            dim: 8,
            max_tokens: 4,
        };
        let enc = BuiltinText::new(&vocab, 8, 4, vb.pp("text")).unwrap();
        (
            TaskMatcher::new(TASKS, &spec, &enc, threshold).unwrap(),
            enc,
        )
    }

    #[test]
    fn hostile_texts_are_refused_naming_known_tasks() {
        let (m, enc) = matcher(None);
        for text in [
            "ПОЛИТЬ чайник",
            "a b c d e f",
            "%s%n%x",
            "'; DROP TABLE tasks; --",
        ] {
            let e = m.find(&enc, text).unwrap_err();
            let TaskMatchError::Unknown { best, nearest, .. } = &e else {
                panic!("{text}: {e}");
            };
            assert_eq!(*best, 0.0, "{text}");
            assert_eq!(nearest.len(), NEAREST);
            let msg = e.to_string();
            assert!(
                msg.contains("not one the model knows") && msg.contains("'pour kettle'"),
                "{msg}"
            );
        }
    }

    #[test]
    fn known_tasks_and_paraphrases_match_the_right_task() {
        let (m, enc) = matcher(None);
        for t in TASKS {
            let got = m.find(&enc, t).unwrap();
            assert_eq!((got.task.as_str(), got.score), (t, 1.0));
        }
        for (text, want, score) in [
            ("pour the kettle", "pour kettle", 1.0),
            ("Pour the KETTLE, please", "pour kettle", 1.0),
            ("please open the laptop", "open laptop", 1.0),
            ("close  laptop\n", "close laptop", 1.0),
            // One extra known word: still the task whose words come first.
            ("pour the kettle into the mug", "pour kettle", 0.8),
            ("pour the mug into the kettle", "pour mug", 0.8),
            ("fill the mug from the kettle", "fill mug", 0.8),
        ] {
            let got = m.find(&enc, text).unwrap();
            assert_eq!(got.task, want, "{text}");
            assert!((got.score - score).abs() < 1e-9, "{text}: {}", got.score);
            assert_eq!(got.nearest[0].task, want);
        }
    }

    #[test]
    fn half_a_task_is_refused_with_its_candidates() {
        let (m, enc) = matcher(None);
        // The object alone: even "kettle", which only one task has, needs its verb.
        for (text, candidates) in [
            ("kettle", vec!["pour kettle"]),
            ("laptop", vec!["close laptop", "open laptop"]),
            ("the mug", vec!["fill mug", "pour mug"]),
            ("pour", vec!["pour bottle", "pour bucket", "pour kettle"]),
            (
                "pour чайник",
                vec!["pour bottle", "pour bucket", "pour kettle"],
            ),
        ] {
            match m.find(&enc, text) {
                Err(TaskMatchError::Unknown { best, nearest, .. }) => {
                    assert!((best - 2.0 / 3.0).abs() < 1e-9, "{text}: {best}");
                    let named: Vec<&str> = nearest
                        .iter()
                        .filter(|s| s.score == best)
                        .map(|s| s.task.as_str())
                        .collect();
                    assert_eq!(named, candidates, "{text}");
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        // A lower threshold accepts it.
        let (lax, enc) = matcher(Some(0.6));
        assert_eq!(lax.find(&enc, "kettle").unwrap().task, "pour kettle");
    }

    #[test]
    fn scores_fall_as_the_text_drifts_from_the_task() {
        let (m, enc) = matcher(None);
        let score = |text: &str| {
            m.scores(&enc, text)
                .unwrap()
                .into_iter()
                .find(|s| s.task == "pour kettle")
                .unwrap()
                .score
        };
        let ladder = [
            "pour kettle",
            "pour the kettle into the mug",
            "kettle",
            "pour kettle bucket mug bottle",
            "a b c d e f",
        ];
        let s: Vec<f64> = ladder.iter().map(|t| score(t)).collect();
        assert!(s.windows(2).all(|w| w[0] > w[1]), "{ladder:?}: {s:?}");
        assert_eq!(s[4], 0.0);
        // Every list is best first.
        let all = m.scores(&enc, "pour the kettle into the mug").unwrap();
        assert_eq!(all.len(), TASKS.len());
        assert!(all.windows(2).all(|w| w[0].score >= w[1].score));
    }

    #[test]
    fn thresholds_outside_zero_one_and_empty_task_lists_are_errors() {
        let (_, enc) = matcher(None);
        let spec = TextSpec::Builtin {
            vocab: vec![],
            dim: 8,
            max_tokens: 4,
        };
        for t in [-0.1, 1.5, f64::NAN] {
            assert!(matches!(
                TaskMatcher::new(TASKS, &spec, &enc, Some(t)),
                Err(TaskMatchError::BadThreshold(_))
            ));
        }
        let (m, _) = matcher(None);
        assert!(matches!(m.find(&enc, " \n"), Err(TaskMatchError::Empty)));
        let none = TaskMatcher::new([], &spec, &enc, None).unwrap();
        assert!(matches!(
            none.find(&enc, "pour kettle"),
            Err(TaskMatchError::NoTasks { .. })
        ));
        // Threshold 0 accepts anything, still naming the (arbitrary) nearest task.
        let (all, enc) = matcher(Some(0.0));
        assert_eq!(all.find(&enc, "a b c").unwrap().score, 0.0);
    }
}

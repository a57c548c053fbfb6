//! A campaign's scenario file (`scenarios/*.toml`): the base model, the rounds, and per round
//! the rollout, goal-shifting, the dataset mix, Stage I and Stage II and the evaluation.
//!
//! Every section is read with unknown keys refused, and every setting that cannot run (zero
//! rounds, G < 2, a path that is not there) is refused naming its key, before anything runs.
//! `[[round]]` tables override any section's keys for one round (`round = 2`, then
//! `sft.steps = 40`); `[[variant]]` tables name ablations run with the same seeds.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context};
use sega_actors::learner::schedule::LrDecay;
use serde::{Deserialize, Serialize};

/// A parsed and checked scenario: everything a campaign needs, per round already merged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scenario {
    pub name: String,
    pub base: Base,
    pub seed: u64,
    pub screen: Screen,
    pub prompt: PromptChoice,
    /// Where every phase's model runs (`--device`).
    pub device: sega_actors::inference::model::device::DeviceSpec,
    /// The screenshot in every prompt (`false`: `--no-image` everywhere, a text agent that
    /// reads the `{screen}` slot instead).
    pub image: bool,
    /// Round 1 first.
    pub rounds: Vec<RoundSettings>,
    /// The full campaign first, then each ablation.
    pub variants: Vec<Variant>,
}

/// Where round 1's policy comes from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Base {
    /// A fresh sega-tiny (`segactl model init`) with these settings.
    Init(InitSettings),
    /// A checkpoint directory (absolute once parsed).
    Checkpoint(PathBuf),
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitSettings {
    /// `segactl model init --seed`.
    pub seed: u64,
    /// `--vocab-size` (the tool's default when absent).
    pub vocab_size: Option<usize>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Screen {
    pub width: u32,
    pub height: u32,
}

impl Default for Screen {
    fn default() -> Screen {
        Screen {
            width: 360,
            height: 800,
        }
    }
}

/// The prompt template every phase uses (rollout, training, evaluation alike).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptChoice {
    /// The paper's SE-GA template.
    Paper,
    /// `PromptTemplate::compact()`: the same slots under a one-line system turn.
    Compact,
    /// `PromptTemplate::compact_screen()`: compact, plus the screen's accessibility text
    /// (element labels and positions), for a model too small to ground from pixels alone.
    CompactScreen,
    /// `PromptTemplate::compact_screen_answer()`: compact_screen answering with the `<Answer>`
    /// section alone (no reasoning sections, no history summary).
    CompactScreenAnswer,
    /// `PromptTemplate::compact_labels_answer()`: compact_screen_answer grounded by label (the
    /// elements listed by label alone; a tap answers with the label it names).
    CompactLabelsAnswer,
    /// A template JSON file (absolute once parsed).
    File(PathBuf),
}

/// One round's settings, after its `[[round]]` overrides.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RoundSettings {
    pub rollout: Rollout,
    pub goal_shift: GoalShift,
    pub data: Data,
    pub sft: Sft,
    pub grpo: Grpo,
    pub eval: Eval,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Rollout {
    /// Template name prefixes (`clock.`), all templates when empty.
    pub tasks: Vec<String>,
    pub per_template: u32,
    /// Replicas of each instance.
    pub group_size: u32,
    pub workers: usize,
    /// 0 keeps each task's own budget.
    pub max_steps: u32,
    pub max_new_tokens: usize,
    pub temperature: f32,
    /// TTME on (the memory below) or off (`--memory off`).
    pub ttme: bool,
    /// `carry`: one memory directory for the whole campaign, growing round after round;
    /// `round`: a fresh one each round.
    pub memory: MemoryScope,
}

impl Default for Rollout {
    fn default() -> Rollout {
        Rollout {
            tasks: Vec::new(),
            per_template: 2,
            group_size: 1,
            workers: 2,
            max_steps: 0,
            max_new_tokens: 96,
            temperature: 1.0,
            ttme: true,
            memory: MemoryScope::Carry,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemoryScope {
    Carry,
    Round,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GoalShift {
    /// D_GS relabels in D_evolve (off: `data build --no-gs`).
    pub enabled: bool,
}

impl Default for GoalShift {
    fn default() -> GoalShift {
        GoalShift { enabled: true }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Data {
    /// D_ground rows (the paper: 2K).
    pub ground: usize,
    /// D_evolve rows at most (the paper: 2K).
    pub evolve: usize,
    pub grounding_share: f64,
    pub per_screen: usize,
    /// `round`: this round's rollout only; `all`: every round's so far.
    pub runs: RunScope,
    /// With TTME on, D_ground's oracle rows recall C^sem / C^exp from the rollout's memory
    /// (`data build --memory`), so the next round's model has met TTME prompts in training;
    /// `false` leaves them empty there.
    pub recall: bool,
}

impl Default for Data {
    fn default() -> Data {
        Data {
            ground: 2000,
            evolve: 2000,
            grounding_share: 0.5,
            per_screen: 3,
            runs: RunScope::Round,
            recall: true,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunScope {
    Round,
    All,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Sft {
    pub enabled: bool,
    pub steps: u64,
    pub lr: f64,
    pub global_batch: usize,
    pub micro_batch: usize,
    /// 0 trains every weight; r > 0 trains a LoRA adapter that is merged into the round's model.
    pub lora_rank: usize,
    pub checkpoint_every: u64,
    /// Linear learning-rate warm-up steps, then `lr_decay` (`constant` or `cosine`, down to
    /// `lr_min_ratio` × `lr` at the last step).
    pub warmup_steps: u64,
    pub lr_decay: LrDecay,
    pub lr_min_ratio: f64,
}

impl Default for Sft {
    fn default() -> Sft {
        Sft {
            enabled: true,
            steps: 100,
            lr: 2e-6,
            global_batch: 16,
            micro_batch: 4,
            lora_rank: 0,
            checkpoint_every: 10,
            warmup_steps: 0,
            lr_decay: LrDecay::Constant,
            lr_min_ratio: 0.1,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Grpo {
    pub enabled: bool,
    /// `offline`: `segactl train grpo` on the round's data. `online`: the round's tasks played
    /// again by the SFT model with the learner beside the rollout (`segactl rollout --learn`).
    pub mode: GrpoMode,
    /// Offline only: an online stage is as long as the rollout it learns beside.
    pub steps: u64,
    pub lr: f64,
    /// Contexts per step (x G completions).
    pub contexts_per_step: usize,
    /// G.
    pub group_size: usize,
    pub max_new_tokens: usize,
    pub temperature: f32,
    pub lora_rank: usize,
    pub beta: f64,
    pub reward: String,
    pub checkpoint_every: u64,
}

/// Where Stage II's samples come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GrpoMode {
    /// The recorded steps of the round's dataset, G completions each (`segactl train grpo`).
    #[default]
    Offline,
    /// The steps a rollout records while it plays, each cast to the online learner, whose
    /// adapters the rollout's next steps run (`segactl rollout --learn`).
    Online,
}

impl Default for Grpo {
    fn default() -> Grpo {
        Grpo {
            enabled: true,
            mode: GrpoMode::Offline,
            steps: 100,
            lr: 2e-5,
            contexts_per_step: 16,
            group_size: 16,
            max_new_tokens: 1024,
            temperature: 1.0,
            lora_rank: 32,
            beta: 0.001,
            reward: "paper".into(),
            checkpoint_every: 10,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Eval {
    /// Held-out instances of these template prefixes (all when empty).
    pub tasks: Vec<String>,
    pub per_template: u32,
    pub workers: usize,
    pub max_new_tokens: usize,
    /// The held-out suite's seed (`segactl eval --seed`).
    pub seed: u64,
    /// Offline benches: `{ bench = "screenspot", data = "DIR" }`.
    pub benches: Vec<OfflineBench>,
}

impl Default for Eval {
    fn default() -> Eval {
        Eval {
            tasks: Vec::new(),
            per_template: 2,
            workers: 2,
            max_new_tokens: 96,
            seed: 0,
            benches: Vec::new(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OfflineBench {
    pub bench: String,
    pub data: PathBuf,
}

const BENCHES: [&str; 4] = [
    "screenspot",
    "androidcontrol-low",
    "androidcontrol-high",
    "guiodyssey",
];

/// What an ablation leaves out.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ablation {
    NoTtme,
    NoGoalShift,
    NoStage2,
}

impl Ablation {
    pub const ALL: [(&'static str, Ablation); 3] = [
        ("no_ttme", Ablation::NoTtme),
        ("no_goal_shift", Ablation::NoGoalShift),
        ("no_stage2", Ablation::NoStage2),
    ];

    pub fn parse(s: &str) -> anyhow::Result<Ablation> {
        Ablation::ALL
            .iter()
            .find(|(n, _)| *n == s)
            .map(|(_, a)| *a)
            .with_context(|| {
                format!("unknown ablation {s:?}; one of no_ttme, no_goal_shift, no_stage2")
            })
    }

    pub fn name(self) -> &'static str {
        Ablation::ALL
            .iter()
            .find(|(_, a)| *a == self)
            .map(|(n, _)| *n)
            .expect("every ablation is named")
    }

    /// `settings` with this part of SE-GA turned off.
    pub fn apply(self, settings: &mut RoundSettings) {
        match self {
            Ablation::NoTtme => settings.rollout.ttme = false,
            Ablation::NoGoalShift => settings.goal_shift.enabled = false,
            Ablation::NoStage2 => settings.grpo.enabled = false,
        }
    }
}

/// A campaign variant: the full loop (no ablation) or SE-GA with parts left out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Variant {
    pub name: String,
    pub ablate: Vec<Ablation>,
}

impl Variant {
    pub fn full() -> Variant {
        Variant {
            name: "full".into(),
            ablate: Vec::new(),
        }
    }

    /// The name of an ablation set: `no_ttme+no_stage2`.
    pub fn of(ablate: &[Ablation]) -> Variant {
        let mut ablate = ablate.to_vec();
        ablate.sort();
        ablate.dedup();
        if ablate.is_empty() {
            return Variant::full();
        }
        let name = ablate
            .iter()
            .map(|a| a.name())
            .collect::<Vec<_>>()
            .join("+");
        Variant { name, ablate }
    }

    /// Round `r`'s settings (1-based) under this variant.
    pub fn round(&self, scenario: &Scenario, r: u32) -> RoundSettings {
        let mut s = scenario.rounds[r as usize - 1].clone();
        for a in &self.ablate {
            a.apply(&mut s);
        }
        s
    }
}

/// The file's shape: sections stay raw tables until each round's overrides are merged in.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    name: String,
    base: String,
    rounds: u32,
    #[serde(default)]
    seed: u64,
    #[serde(default)]
    init: InitSettings,
    #[serde(default)]
    screen: Screen,
    #[serde(default = "default_prompt")]
    prompt: String,
    #[serde(default)]
    device: Option<String>,
    #[serde(default = "yes")]
    image: bool,
    #[serde(default)]
    rollout: toml::Table,
    #[serde(default)]
    goal_shift: toml::Table,
    #[serde(default)]
    data: toml::Table,
    #[serde(default)]
    sft: toml::Table,
    #[serde(default)]
    grpo: toml::Table,
    #[serde(default)]
    eval: toml::Table,
    #[serde(default)]
    round: Vec<toml::Table>,
    #[serde(default)]
    variant: Vec<VariantFile>,
}

fn yes() -> bool {
    true
}

fn default_prompt() -> String {
    "paper".into()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct VariantFile {
    name: String,
    #[serde(default)]
    ablate: Vec<String>,
}

const SECTIONS: [&str; 6] = ["rollout", "goal_shift", "data", "sft", "grpo", "eval"];

impl Scenario {
    /// Reads and checks a scenario file; relative paths in it are relative to its directory.
    pub fn load(path: &Path) -> anyhow::Result<Scenario> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading scenario {}", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let dir = std::path::absolute(dir).context("resolving the scenario's directory")?;
        Scenario::parse(&text, &dir).with_context(|| format!("scenario {}", path.display()))
    }

    /// Parses scenario text whose relative paths are relative to `dir`.
    pub fn parse(text: &str, dir: &Path) -> anyhow::Result<Scenario> {
        let file: File = toml::from_str(text)?;
        ensure!(
            file.rounds >= 1,
            "`rounds` must be at least 1, not {}",
            file.rounds
        );
        ensure!(
            !file.name.is_empty()
                && file
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)),
            "`name` {:?} must be letters, digits, `-`, `_` or `.`",
            file.name
        );
        let base = match file.base.as_str() {
            "init" => Base::Init(file.init.clone()),
            p => Base::Checkpoint(dir.join(p)),
        };
        let prompt = match file.prompt.as_str() {
            "paper" => PromptChoice::Paper,
            "compact" => PromptChoice::Compact,
            "compact_screen" => PromptChoice::CompactScreen,
            "compact_screen_answer" => PromptChoice::CompactScreenAnswer,
            "compact_labels_answer" => PromptChoice::CompactLabelsAnswer,
            p => PromptChoice::File(dir.join(p)),
        };
        let device = match &file.device {
            Some(d) => d.parse().map_err(|e| anyhow::anyhow!("`device`: {e}"))?,
            None => Default::default(),
        };
        check_screen(&file.screen)?;
        let rounds = rounds(&file, dir)?;
        let variants = variants(&file.variant)?;
        Ok(Scenario {
            name: file.name,
            base,
            seed: file.seed,
            screen: file.screen,
            prompt,
            device,
            image: file.image,
            rounds,
            variants,
        })
    }

    /// What parsing cannot know: the paths exist and the device is in this build. A campaign
    /// checks this before its first phase.
    pub fn check(&self) -> anyhow::Result<()> {
        if let Base::Checkpoint(p) = &self.base {
            ensure!(
                p.join("config.json").is_file(),
                "`base` {} is not a checkpoint directory (no config.json); `init` starts from a fresh sega-tiny",
                p.display()
            );
        }
        if let PromptChoice::File(p) = &self.prompt {
            sega_actors::prompt::PromptTemplate::load(p).context("`prompt`")?;
        }
        self.device.check().context("`device`")?;
        for (i, r) in self.rounds.iter().enumerate() {
            for b in &r.eval.benches {
                ensure!(
                    b.data.is_dir(),
                    "round {}: eval.benches: {} data {} is not a directory",
                    i + 1,
                    b.bench,
                    b.data.display()
                );
            }
        }
        Ok(())
    }
}

fn check_screen(s: &Screen) -> anyhow::Result<()> {
    ensure!(
        (240..=4096).contains(&s.width) && (320..=8192).contains(&s.height),
        "`screen` {}x{} is out of range (width 240-4096, height 320-8192)",
        s.width,
        s.height
    );
    Ok(())
}

/// Each round's sections: the file's, with that round's `[[round]]` keys merged over them.
fn rounds(file: &File, dir: &Path) -> anyhow::Result<Vec<RoundSettings>> {
    let mut overrides = vec![None; file.rounds as usize];
    for (i, t) in file.round.iter().enumerate() {
        let r = t
            .get("round")
            .and_then(toml::Value::as_integer)
            .with_context(|| format!("[[round]] #{}: needs `round = N`", i + 1))?;
        ensure!(
            (1..=file.rounds as i64).contains(&r),
            "[[round]] #{}: `round = {r}` is not within 1..={}",
            i + 1,
            file.rounds
        );
        let slot = &mut overrides[r as usize - 1];
        ensure!(slot.is_none(), "[[round]]: round {r} is given twice");
        for key in t.keys().filter(|k| *k != "round") {
            ensure!(
                SECTIONS.contains(&key.as_str()),
                "[[round]] round {r}: unknown key `{key}` (sections: {})",
                SECTIONS.join(", ")
            );
        }
        *slot = Some(t);
    }
    let base = [
        &file.rollout,
        &file.goal_shift,
        &file.data,
        &file.sft,
        &file.grpo,
        &file.eval,
    ];
    overrides
        .iter()
        .enumerate()
        .map(|(i, over)| {
            let at = match over {
                Some(_) => format!("round {}: ", i + 1),
                None => String::new(),
            };
            let section = |n: usize| -> toml::Table {
                let mut t = base[n].clone();
                if let Some(toml::Value::Table(o)) = over.and_then(|o| o.get(SECTIONS[n])) {
                    t.extend(o.clone());
                }
                t
            };
            let s = RoundSettings {
                rollout: read(section(0), &at, "rollout")?,
                goal_shift: read(section(1), &at, "goal_shift")?,
                data: read(section(2), &at, "data")?,
                sft: read(section(3), &at, "sft")?,
                grpo: read(section(4), &at, "grpo")?,
                eval: read(section(5), &at, "eval")?,
            };
            check_round(s, dir).with_context(|| format!("{at}settings"))
        })
        .collect()
}

fn read<T: serde::de::DeserializeOwned>(t: toml::Table, at: &str, name: &str) -> anyhow::Result<T> {
    T::deserialize(toml::Value::Table(t)).map_err(|e| anyhow::anyhow!("{at}[{name}]: {e}"))
}

/// The settings no phase could run with, each refused by its key.
fn check_round(mut s: RoundSettings, dir: &Path) -> anyhow::Result<RoundSettings> {
    let r = &s.rollout;
    ensure!(
        r.per_template >= 1,
        "rollout.per_template must be at least 1"
    );
    ensure!(r.group_size >= 1, "rollout.group_size must be at least 1");
    ensure!(r.workers >= 1, "rollout.workers must be at least 1");
    ensure!(
        r.max_new_tokens >= 1,
        "rollout.max_new_tokens must be at least 1"
    );
    ensure!(
        r.temperature >= 0.0,
        "rollout.temperature must not be negative"
    );
    for (key, tasks) in [("rollout.tasks", &r.tasks), ("eval.tasks", &s.eval.tasks)] {
        ensure!(
            !sega_actors::emulator::sim::tasks::suite(0, 1, tasks).is_empty(),
            "{key} {tasks:?} matches no SimWorld template (`segactl sim tasks` lists them)"
        );
    }
    let d = &s.data;
    ensure!(
        (0.0..=1.0).contains(&d.grounding_share),
        "data.grounding_share {} is not within 0..1",
        d.grounding_share
    );
    ensure!(d.per_screen >= 1, "data.per_screen must be at least 1");
    ensure!(
        d.ground + d.evolve >= 1,
        "data.ground and data.evolve are both 0"
    );
    let t = &s.sft;
    if t.enabled {
        ensure!(
            t.steps >= 1,
            "sft.steps must be at least 1 (or sft.enabled = false)"
        );
        ensure!(t.lr > 0.0, "sft.lr must be above 0");
        ensure!(t.global_batch >= 1, "sft.global_batch must be at least 1");
        ensure!(
            (1..=t.global_batch).contains(&t.micro_batch),
            "sft.micro_batch must be within 1..=sft.global_batch"
        );
        ensure!(
            (0.0..=1.0).contains(&t.lr_min_ratio),
            "sft.lr_min_ratio {} is not within 0..1",
            t.lr_min_ratio
        );
    }
    let g = &s.grpo;
    if g.enabled {
        ensure!(
            g.steps >= 1 || g.mode == GrpoMode::Online,
            "grpo.steps must be at least 1 (or grpo.enabled = false)"
        );
        ensure!(
            g.lora_rank >= 1 || g.mode == GrpoMode::Offline,
            "grpo.lora_rank must be at least 1 with grpo.mode = \"online\": the online learner \
             publishes LoRA adapters to the rollout it learns beside"
        );
        ensure!(
            g.group_size >= 2,
            "grpo.group_size (G) must be at least 2: a group of one has no advantage, not {}",
            g.group_size
        );
        ensure!(g.lr > 0.0, "grpo.lr must be above 0");
        ensure!(
            g.contexts_per_step >= 1,
            "grpo.contexts_per_step must be at least 1"
        );
        ensure!(
            g.max_new_tokens >= 1,
            "grpo.max_new_tokens must be at least 1"
        );
        ensure!(g.temperature > 0.0, "grpo.temperature must be above 0");
        ensure!(
            sega_actors::learner::reward::RewardConfig::named(&g.reward).is_some(),
            "grpo.reward {:?} is not `paper` or `released`",
            g.reward
        );
    }
    let e = &mut s.eval;
    ensure!(e.per_template >= 1, "eval.per_template must be at least 1");
    ensure!(e.workers >= 1, "eval.workers must be at least 1");
    ensure!(
        e.max_new_tokens >= 1,
        "eval.max_new_tokens must be at least 1"
    );
    for b in &mut e.benches {
        ensure!(
            BENCHES.contains(&b.bench.as_str()),
            "eval.benches: unknown bench {:?} (one of {})",
            b.bench,
            BENCHES.join(", ")
        );
        b.data = dir.join(&b.data);
    }
    Ok(s)
}

fn variants(files: &[VariantFile]) -> anyhow::Result<Vec<Variant>> {
    let mut out = vec![Variant::full()];
    let mut names = BTreeSet::from(["full".to_string()]);
    for v in files {
        let ablate = v
            .ablate
            .iter()
            .map(|a| Ablation::parse(a))
            .collect::<anyhow::Result<Vec<_>>>()
            .with_context(|| format!("[[variant]] {:?}: ablate", v.name))?;
        if ablate.is_empty() {
            bail!(
                "[[variant]] {:?}: `ablate` is empty (the full campaign always runs)",
                v.name
            );
        }
        ensure!(
            names.insert(v.name.clone()),
            "[[variant]] {:?} is named twice (or `full`, the campaign itself)",
            v.name
        );
        let mut variant = Variant::of(&ablate);
        variant.name = v.name.clone();
        out.push(variant);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"
name = "t"
base = "init"
rounds = 3
seed = 5
prompt = "compact"
[rollout]
tasks = ["clock."]
workers = 1
[grpo]
group_size = 4
[eval]
tasks = ["clock."]
[[round]]
round = 2
sft = { steps = 7 }
[[variant]]
name = "no_ttme"
ablate = ["no_ttme"]
"#;

    fn parse(text: &str) -> anyhow::Result<Scenario> {
        let s = Scenario::parse(text, Path::new("/nonexistent"))?;
        s.check()?;
        Ok(s)
    }

    #[test]
    fn rounds_take_their_overrides_and_variants_their_ablations() {
        let s = parse(OK).unwrap();
        assert_eq!(s.rounds.len(), 3);
        assert_eq!(s.rounds[0].sft.steps, Sft::default().steps);
        assert_eq!(s.rounds[1].sft.steps, 7);
        assert_eq!(s.rounds[1].sft.lr, Sft::default().lr, "other keys stay");
        assert_eq!(s.rounds[2].rollout.workers, 1);
        assert_eq!(s.prompt, PromptChoice::Compact);
        let answer = parse(&OK.replace(
            r#"prompt = "compact""#,
            r#"prompt = "compact_screen_answer""#,
        ))
        .unwrap();
        assert_eq!(answer.prompt, PromptChoice::CompactScreenAnswer);
        let labels = parse(&OK.replace(
            r#"prompt = "compact""#,
            r#"prompt = "compact_labels_answer""#,
        ))
        .unwrap();
        assert_eq!(labels.prompt, PromptChoice::CompactLabelsAnswer);
        assert_eq!(s.variants.len(), 2);
        let v = &s.variants[1];
        assert!(!v.round(&s, 1).rollout.ttme);
        assert!(s.variants[0].round(&s, 1).rollout.ttme);
        assert_eq!(
            Variant::of(&[Ablation::NoStage2, Ablation::NoTtme]).name,
            "no_ttme+no_stage2"
        );
    }

    /// Each refusal names the key that caused it.
    #[test]
    fn impossible_settings_are_refused_naming_the_key() {
        let cases: &[(&str, &str, &str)] = &[
            ("rounds = 3", "rounds = 0", "`rounds`"),
            ("group_size = 4", "group_size = 1", "grpo.group_size"),
            ("workers = 1", "workers = 1\ncolour = 3", "colour"),
            ("seed = 5", "seed = 5\nwat = 1", "wat"),
            ("sft = { steps = 7 }", "sft = { stepz = 7 }", "stepz"),
            ("round = 2", "round = 9", "round = 9"),
            ("base = \"init\"", "base = \"no/such/dir\"", "`base`"),
            ("[\"no_ttme\"]", "[\"no_memory\"]", "no_memory"),
            (
                "tasks = [\"clock.\"]\nworkers",
                "tasks = [\"zzz.\"]\nworkers",
                "rollout.tasks",
            ),
            (
                "[eval]",
                "[eval]\nbenches = [{ bench = \"screenspot\", data = \"nope\" }]",
                "eval.benches",
            ),
            ("[grpo]", "[grpo]\nreward = \"best\"", "grpo.reward"),
            (
                "[grpo]",
                "[grpo]\nmode = \"online\"\nlora_rank = 0",
                "grpo.lora_rank",
            ),
            ("[grpo]", "[grpo]\nmode = \"sometimes\"", "mode"),
            (
                "[grpo]",
                "[sft]\nmicro_batch = 99\n[grpo]",
                "sft.micro_batch",
            ),
            ("[grpo]", "[sft]\nlr_decay = \"linear\"\n[grpo]", "lr_decay"),
            (
                "[grpo]",
                "[sft]\nlr_min_ratio = 2.0\n[grpo]",
                "sft.lr_min_ratio",
            ),
            (
                "prompt = \"compact\"",
                "prompt = \"missing.json\"",
                "`prompt`",
            ),
        ];
        for (from, to, key) in cases {
            assert!(OK.contains(from), "{from}");
            let text = OK.replacen(from, to, 1);
            let err = format!("{:#}", parse(&text).expect_err(to));
            assert!(err.contains(key), "{to}: {err}");
        }
    }

    #[test]
    fn the_shipped_scenarios_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                // Parsed only: paper.toml's base is a checkpoint this machine lacks.
                Scenario::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 4, "smoke, cpu, paper and ablations ship");
    }
}

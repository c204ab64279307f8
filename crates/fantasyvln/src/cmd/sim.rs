//! `fantasyvln sim ...`: generate LH-VLN datasets with the embedded house simulator, view an
//! episode, benchmark the simulator.

use std::path::PathBuf;

use anyhow::Context;
use housesim::dataset::{self, GenOptions};
use housesim::{Preset, SimParams, World};
use indicatif::{ProgressBar, ProgressStyle};

/// Subcommands of `fantasyvln sim`.
#[derive(clap::Subcommand)]
pub enum Cmd {
    /// Generate a dataset in the LH-VLN layout (`DIR/task/...`, `episode_task`, `step_task`).
    Gen(GenArgs),
    /// Write the three views of one step and a top-down map with the expert path and targets.
    View(ViewArgs),
    /// Print simulator steps per second (3 views) and dataset generation throughput.
    Bench(BenchArgs),
    /// Serve the embedded simulator over the remote-env protocol fvln-env v1 (msgpack over
    /// HTTP keep-alive) for `eval --env http://HOST:PORT`.
    Serve(ServeArgs),
}

/// Arguments of `sim serve`.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// Dataset directory made by `sim gen` (its houses and episodes are served).
    #[arg(long)]
    data: PathBuf,
    /// Address to bind (127.0.0.1: this machine only).
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0 picks a free one; the chosen address is printed).
    #[arg(long, default_value_t = 8765)]
    port: u16,
}

/// Arguments of `sim gen`.
#[derive(clap::Args)]
pub struct GenArgs {
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// Number of scenes (about 70/10/20 train/val/test by scene id).
    #[arg(long, default_value_t = 3)]
    scenes: usize,
    /// LH tasks per scene.
    #[arg(long, default_value_t = 2)]
    tasks_per_scene: usize,
    /// Dataset seed (same seed, same bytes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// View size in pixels (square).
    #[arg(long, default_value_t = 366)]
    size: u32,
    /// House size preset: small, default, studio (3 rooms, large-furniture targets, an
    /// expert that stops facing them) or arena (one room, six distinct pieces of furniture, the
    /// studio's expert).
    #[arg(long, default_value = "default")]
    preset: Preset,
}

/// Arguments of `sim view`.
#[derive(clap::Args)]
pub struct ViewArgs {
    /// Dataset directory made by `sim gen`.
    #[arg(long)]
    data: PathBuf,
    /// Episode: its id (`batch_N/<n>/<instruction>`), its task folder, or its index in
    /// `--split all` order.
    #[arg(long)]
    episode: String,
    /// Step (index into the step folders, 0 = the initial observation).
    #[arg(long, default_value_t = 0)]
    step: usize,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

/// Arguments of `sim bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// View size in pixels.
    #[arg(long, default_value_t = 366, value_parser = super::flags::view_size)]
    size: u32,
    /// Steps per walker.
    #[arg(long, default_value_t = 600)]
    steps: usize,
    /// Scenes of the generation benchmark.
    #[arg(long, default_value_t = 2)]
    gen_scenes: usize,
    /// Tasks per scene of the generation benchmark.
    #[arg(long, default_value_t = 2)]
    gen_tasks: usize,
}

/// Runs a `sim` subcommand.
pub fn run(cmd: Cmd) -> anyhow::Result<i32> {
    match cmd {
        Cmd::Gen(a) => gen(a),
        Cmd::View(a) => view(a),
        Cmd::Bench(a) => bench(a),
        Cmd::Serve(a) => serve(a),
    }
}

fn gen(a: GenArgs) -> anyhow::Result<i32> {
    let total = a.scenes * a.tasks_per_scene;
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} sim gen [{bar:40}] {pos}/{len} tasks {elapsed}/{eta}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    let opts = GenOptions {
        scenes: a.scenes,
        tasks_per_scene: a.tasks_per_scene,
        seed: a.seed,
        size: a.size,
        preset: a.preset,
    };
    let s = dataset::generate(&a.out, &opts, &|n| bar.set_position(n as u64))?;
    bar.finish_and_clear();
    println!(
        "wrote {}: {} scenes, {} LH tasks, {} step tasks, {} steps, {} images in {:.1} s ({:.2} tasks/s, {:.0} images/s)",
        a.out.display(),
        s.scenes,
        s.tasks,
        s.step_tasks,
        s.steps,
        s.images,
        s.seconds,
        s.tasks as f64 / s.seconds,
        s.images as f64 / s.seconds
    );
    Ok(0)
}

fn view(a: ViewArgs) -> anyhow::Result<i32> {
    let ds = lhvln::format::Dataset::open(&a.data)?;
    let tasks = ds.lh_tasks(lhvln::format::Split::All)?;
    let wanted = a.episode.trim_end_matches('/');
    let task = tasks
        .iter()
        .find(|t| t.episode_id() == wanted || t.rel_dir == wanted || t.dir == std::path::Path::new(wanted))
        .or_else(|| wanted.parse::<usize>().ok().and_then(|i| tasks.get(i)))
        .with_context(|| {
            format!(
                "episode {wanted:?} not found in {} ({} LH tasks; pass an id such as {:?} or an index)",
                a.data.display(),
                tasks.len(),
                tasks.first().map(|t| t.episode_id()).unwrap_or_default()
            )
        })?;
    let traj = ds.trajectory(task)?;
    let st = traj.get(a.step).with_context(|| {
        format!(
            "--step {} out of range: episode {} has {} steps",
            a.step,
            task.episode_id(),
            traj.len()
        )
    })?;
    let views = lhvln::format::io::read_views(&st.dir)?;
    let params = SimParams::read(&a.data)?;
    let world = World::new(params.house(&task.config.scene)?);
    let path: Vec<(f64, f64)> = traj
        .iter()
        .map(|s| (s.pose.position[0], s.pose.position[2]))
        .collect();
    let mut targets = Vec::new();
    for t in task.config.targets()? {
        let cells = world.target_cells(&t.category, &t.region)?;
        targets.push(world.house.grid.center_of(cells[0]));
    }
    let agent = Some((
        st.pose.position[0],
        st.pose.position[2],
        ((st.pose.yaw_deg - 180) as f64).to_radians(),
    ));
    let img = housesim::topdown::composite(&views, &world.house, &path, &targets, agent);
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("encoding PNG")?;
    lhvln::format::io::write_atomic(&a.out, &bytes)?;
    println!(
        "wrote {} ({}: step {} of {}, folder {})",
        a.out.display(),
        task.episode_id(),
        a.step,
        traj.len(),
        st.folder.name()
    );
    Ok(0)
}

fn bench(a: BenchArgs) -> anyhow::Result<i32> {
    let b = housesim::bench::step_bench(a.size, a.steps);
    let cpu = b
        .single_core_cpu_sps
        .map(|c| format!("{c:.0} steps per CPU-second of that thread; "))
        .unwrap_or_default();
    println!(
        "sim step (action + 3 views at {0}x{0}): {1:.0} steps/s on one thread ({cpu}wall clock, includes waiting on other load), {2:.0} steps/s on {3} threads",
        b.size, b.single_core_sps, b.all_cores_sps, b.threads
    );
    let dir = std::env::temp_dir().join(format!("fantasyvln-sim-bench-{}", std::process::id()));
    let s = housesim::bench::gen_bench(&dir, a.gen_scenes, a.gen_tasks, a.size, Preset::Default);
    let _ = std::fs::remove_dir_all(&dir);
    let (s, cpu) = s?;
    let per_cpu = cpu
        .map(|c| {
            format!(
                ", {:.0} images per CPU-second, {c:.1} CPU-s",
                s.images as f64 / c
            )
        })
        .unwrap_or_default();
    println!(
        "sim gen ({} scenes x {} tasks, {}x{}): {:.2} tasks/s, {:.0} images/s wall ({} images, {} steps in {:.1} s on {} threads{per_cpu})",
        a.gen_scenes,
        a.gen_tasks,
        a.size,
        a.size,
        s.tasks as f64 / s.seconds,
        s.images as f64 / s.seconds,
        s.images,
        s.steps,
        s.seconds,
        rayon::current_num_threads()
    );
    Ok(0)
}

fn serve(a: ServeArgs) -> anyhow::Result<i32> {
    use lhvln::remote::{action_names, Hello, Host, Sensors, VERSION};
    let params = SimParams::read(&a.data)?;
    let dataset = lhvln::format::Dataset::open(&a.data)?;
    let maker = std::sync::Arc::new(super::eval::EnvMaker::new("sim", &a.data)?);
    let hello = Hello {
        v: VERSION,
        server: concat!("fantasyvln-sim/", env!("CARGO_PKG_VERSION")).into(),
        simulator: "housesim".into(),
        actions: action_names(),
        action_space: [
            ("move_forward".to_string(), 0.25),
            ("turn_left".to_string(), 30.0),
            ("turn_right".to_string(), 30.0),
        ]
        .into_iter()
        .collect(),
        sensors: Sensors {
            views: vec!["left".into(), "front".into(), "right".into()],
            size: params.size,
        },
        success_distance: 1.0,
        max_steps: 500,
    };
    let host = Host::new(
        hello,
        Box::new(move |ep| Ok(Box::new(maker.house(ep)?) as Box<dyn lhvln::Env + Send>)),
        Box::new(move |split, step_tasks| {
            let split: lhvln::format::Split = split.parse()?;
            dataset.episodes(split, step_tasks)
        }),
    );
    super::env_server::serve_blocking(&format!("{}:{}", a.host, a.port), host, &a.data)
}

//! `foresight bench sim`: what the simulated ALOHA world costs on this
//! machine — control steps per second with and without rendering the `top`
//! camera (two sizes, shadows on and off), and the time to plan and roll out
//! one 400-step scripted demonstration.

use std::time::Instant;

use anyhow::Result;
use foresight_drivers::sim::{demonstrate, AlohaTask, EndEffectorWorld, JointWorld, EPISODE_STEPS};
use serde::Serialize;

#[derive(Debug, Serialize)]
struct StepResult {
    task: &'static str,
    /// "none" or `<width>x<height>`.
    render: String,
    shadows: bool,
    steps: u32,
    steps_per_s: f64,
}

#[derive(Debug, Serialize)]
struct DemoResult {
    task: &'static str,
    steps: usize,
    seconds: f64,
}

fn time_steps(world: &mut JointWorld, steps: u32, render: Option<(u32, u32, bool)>) -> Result<f64> {
    let target = world.qpos()?;
    let mut frame = render.map(|(w, h, _)| vec![0u8; (w * h * 3) as usize]).unwrap_or_default();
    let t0 = Instant::now();
    for _ in 0..steps {
        world.step(&target)?;
        if let Some((w, h, shadows)) = render {
            world.render_into("top", w, h, shadows, &mut frame)?;
        }
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}

pub fn run(json: bool, steps: u32) -> Result<()> {
    let mut step_results = Vec::new();
    let mut demo_results = Vec::new();
    for task in [AlohaTask::TransferCube, AlohaTask::Insertion] {
        let mut world = JointWorld::new(task)?;
        world.reset(0)?;
        // Warm up: the first render creates the GL context.
        time_steps(&mut world, 5, Some((320, 240, false)))?;
        let configs: [(Option<(u32, u32)>, bool); 5] = [
            (None, false),
            (Some((640, 480)), false),
            (Some((640, 480)), true),
            (Some((320, 240)), false),
            (Some((320, 240)), true),
        ];
        for (size, shadows) in configs {
            // Rendering is ~100× slower than physics: fewer steps keep the run short.
            let n = if size.is_some() { (steps / 10).max(10) } else { steps };
            let rate = time_steps(&mut world, n, size.map(|(w, h)| (w, h, shadows)))?;
            let render = size.map_or("none".to_string(), |(w, h)| format!("{h}x{w}"));
            eprintln!("bench sim: {} render {render} shadows {shadows}: {rate:.1} steps/s", task.as_str());
            step_results.push(StepResult { task: task.as_str(), render, shadows, steps: n, steps_per_s: rate });
        }
        let mut ee = EndEffectorWorld::new(task)?;
        demonstrate(&mut ee, 0)?;
        let t0 = Instant::now();
        let demo = demonstrate(&mut ee, 1)?;
        let seconds = t0.elapsed().as_secs_f64();
        eprintln!("bench sim: {} demonstration of {EPISODE_STEPS} steps: {seconds:.3} s", task.as_str());
        demo_results.push(DemoResult { task: task.as_str(), steps: demo.joints.len() - 1, seconds });
    }
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"steps": step_results, "demonstrations": demo_results}))?
        );
    } else {
        println!("{:<14} {:>9} {:>8} {:>10}", "task", "render", "shadows", "steps/s");
        for r in &step_results {
            println!("{:<14} {:>9} {:>8} {:>10.1}", r.task, r.render, r.shadows, r.steps_per_s);
        }
        for d in &demo_results {
            println!("{:<14} one {}-step demonstration: {:.3} s", d.task, d.steps, d.seconds);
        }
    }
    Ok(())
}

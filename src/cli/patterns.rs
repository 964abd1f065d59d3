use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use skinrig::pattern::PatternSet;

#[derive(Debug, Args)]
pub struct PatternsArgs {
    #[command(subcommand)]
    pub command: PatternsCommand,
}

#[derive(Debug, Subcommand)]
pub enum PatternsCommand {
    /// Name every shipped pattern set.
    List,
    /// Rasterise a set (shipped name or TOML path) as 8-bit PNGs, one per pattern.
    Render {
        /// Shipped set name or path to a pattern-set TOML file.
        set: String,
        /// Output folder: a new or empty one (created; one holding files is refused, so two
        /// sets never mix).
        #[arg(long)]
        out: PathBuf,
        /// Projector width in pixels.
        #[arg(long, default_value_t = 1920)]
        width: u32,
        /// Projector height in pixels.
        #[arg(long, default_value_t = 1080)]
        height: u32,
    },
    /// Print a set's patterns with lit fraction, period and the coverage check; exits 1 when
    /// the set fails the coverage check (some pixel never lit or never dark).
    Show {
        set: String,
        /// Blur half-width (projector px) the coverage check allows for.
        #[arg(long, default_value_t = 1.0)]
        blur_half_width_px: f64,
    },
}

/// Largest side of a rendered raster: twice an 8K projector's width.
const MAX_RENDER_SIDE_PX: u32 = 16384;

pub fn run(a: PatternsArgs) -> anyhow::Result<()> {
    match a.command {
        PatternsCommand::List => {
            for name in PatternSet::shipped_names() {
                let set = PatternSet::shipped(name)?;
                println!(
                    "{name:<20} {:>3} patterns  {}",
                    set.patterns.len(),
                    set.description
                );
            }
        }
        PatternsCommand::Render {
            set,
            out,
            width,
            height,
        } => {
            anyhow::ensure!(
                width > 0 && height > 0,
                "--width and --height must be positive (got {width}x{height})"
            );
            // An 8K projector is 7680x4320; a raster is one byte a pixel, written per pattern.
            anyhow::ensure!(
                width <= MAX_RENDER_SIDE_PX && height <= MAX_RENDER_SIDE_PX,
                "--width and --height must be at most {MAX_RENDER_SIDE_PX} px, the largest \
                 projector raster rendered (got {width}x{height})"
            );
            let set = PatternSet::resolve(&set)?;
            skinrig::io::claim_output_dir(&out).context("--out")?;
            for (i, p) in set.patterns.iter().enumerate() {
                let path = out.join(format!("{i:03}-{}.png", p.name));
                let raster = p.render_u8(width, height, &set.gamma);
                skinrig::io::write_png8_gray(&path, width as usize, height as usize, &raster)?;
            }
            println!(
                "wrote {} patterns of '{}' at {width}x{height} to {}",
                set.patterns.len(),
                set.name,
                out.display()
            );
        }
        PatternsCommand::Show {
            set,
            blur_half_width_px,
        } => {
            let set = PatternSet::resolve(&set)?;
            println!("{}: {}", set.name, set.description);
            for (i, p) in set.patterns.iter().enumerate() {
                let period = p
                    .period_px()
                    .map(|[x, y]| format!("{x}x{y} px"))
                    .unwrap_or_else(|| "-".into());
                println!(
                    "{i:3} {:<28} lit {:.4}  period {period}  {:?}",
                    p.name,
                    p.lit_fraction(),
                    p.role()
                );
            }
            match set.check_coverage(blur_half_width_px) {
                Ok(()) => println!("coverage: ok (blur half-width {blur_half_width_px} px)"),
                Err(e) => {
                    println!("coverage: FAILS: {e}");
                    anyhow::bail!(
                        "pattern set '{}' fails the coverage check at blur half-width \
                         {blur_half_width_px} px: {e}",
                        set.name
                    );
                }
            }
        }
    }
    Ok(())
}

//! Charts that can be read: tick labels tell neighbouring ticks apart, titles and legends are
//! drawn, and `subgoal compare` overlays one series of several runs with the right summary
//! and clear errors.

use subgoal::report::plot::{PALETTE, Series, chart, tick_label};
use subgoal::train::compare::{compare, mean_over_seeds, parse_run};

#[path = "common/scratch.rs"]
mod scratch;
use scratch::Scratch;

#[test]
fn tick_labels_are_short_and_tell_neighbouring_ticks_apart() {
    assert_eq!(tick_label(30000.0, 5000.0), "30k");
    assert_eq!(tick_label(1.5e6, 2.5e5), "1.5M");
    assert_eq!(tick_label(414.33, 113.0), "414");
    assert_eq!(tick_label(0.5, 0.25), "0.5");
    assert_eq!(tick_label(-0.0001, 1.0), "0", "no `-0` beside `1`");
    // Ticks at even fractions of assorted data ranges: five distinct labels each.
    for (lo, hi) in [
        (-57.0, 971.0),
        (1.0, 618.0),
        (0.0, 0.01),
        (0.998, 1.002),
        (10000.0, 30000.0),
        (-3.2e6, 4.1e6),
        (0.0, 1.0),
    ] {
        let step = (hi - lo) / 4.0;
        let labels: Vec<String> = (0..5)
            .map(|k| tick_label(lo + k as f64 * step, step))
            .collect();
        let mut unique = labels.clone();
        unique.dedup();
        assert_eq!(unique.len(), 5, "range [{lo}, {hi}]: {labels:?}");
    }
}

fn count(
    canvas: &subgoal::report::canvas::Canvas,
    color: [u8; 3],
    rows: std::ops::Range<usize>,
) -> usize {
    rows.flat_map(|y| (0..canvas.width).map(move |x| (x, y)))
        .filter(|&(x, y)| canvas.pixel(x, y) == color)
        .count()
}

#[test]
fn charts_draw_a_title_every_series_and_a_legend_for_several() {
    let up: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, i as f64)).collect();
    let down: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, 50.0 - i as f64)).collect();
    let axis = [40, 40, 40];
    let (one, r) = chart(
        "one",
        &[Series {
            name: "up",
            points: &up,
            band: &[],
        }],
    )
    .unwrap();
    assert_eq!((r.x_min, r.x_max, r.y_min, r.y_max), (0.0, 49.0, 0.0, 49.0));
    assert!(count(&one, axis, 0..30) > 20, "a title above the plot");
    assert!(count(&one, PALETTE[0], 0..400) > 100);
    assert_eq!(count(&one, PALETTE[1], 0..400), 0);
    let (two, r) = chart(
        "two",
        &[
            Series {
                name: "up",
                points: &up,
                band: &[],
            },
            Series {
                name: "down",
                points: &down,
                band: &[],
            },
        ],
    )
    .unwrap();
    assert_eq!((r.y_min, r.y_max), (0.0, 50.0));
    assert!(
        count(&two, PALETTE[1], 0..400) > 100,
        "the second series in its own colour"
    );
    // The legend's text sits in the plot area, below the title band.
    assert!(count(&two, axis, 40..80) > count(&one, axis, 40..80) + 20);
    let empty: Vec<(f64, f64)> = vec![(f64::NAN, 1.0)];
    assert!(
        chart(
            "none",
            &[Series {
                name: "x",
                points: &empty,
                band: &[],
            }]
        )
        .is_none()
    );
}

fn write_run(dir: &std::path::Path, evals: &[(u64, f64)], episodes: &[f64]) {
    std::fs::create_dir_all(dir).unwrap();
    let mut text = String::new();
    for (i, r) in episodes.iter().enumerate() {
        text += &format!(
            "{{\"kind\":\"episode\",\"step\":{},\"return\":{r}}}\n",
            10 * (i + 1)
        );
    }
    for (step, r) in evals {
        text += &format!(
            "{{\"kind\":\"eval\",\"step\":{step},\"return_mean\":{r},\"return_std\":1}}\n"
        );
    }
    std::fs::write(dir.join("metrics.jsonl"), text).unwrap();
}

#[test]
fn compare_overlays_runs_and_summarises_each() {
    let dir = Scratch::new("report_charts", "compare");
    let (a, b) = (dir.join("td3-run"), dir.join("hiro-run"));
    write_run(&a, &[(100, 5.0), (200, 9.0), (300, 7.0)], &[1.0, 2.0, 3.0]);
    write_run(&b, &[(100, 4.0), (200, 8.0), (300, 8.0)], &[3.0, 1.0]);
    assert_eq!(parse_run("td3=x/y"), ("td3".to_string(), "x/y".into()));
    assert_eq!(parse_run("runs/hiro-ant").0, "hiro-ant");
    let runs = vec![
        parse_run(&format!("td3={}", a.display())),
        parse_run(b.to_str().unwrap()),
    ];
    let out = dir.join("charts/eval.png");
    let c = compare(&runs, "eval_return_mean", &out).unwrap();
    assert!(out.exists());
    assert_eq!(c.runs[0].name, "td3");
    assert_eq!(c.runs[1].name, "hiro-run");
    assert_eq!(
        (c.runs[0].last, c.runs[0].best),
        ((300.0, 7.0), (200.0, 9.0))
    );
    assert_eq!(
        (c.runs[1].last, c.runs[1].best),
        ((300.0, 8.0), (200.0, 8.0)),
        "best: where the largest value was first reached"
    );
    let text = c.table().render();
    assert!(text.contains("td3") && text.contains("9.000"), "{text}");
    // Reward per episode: x is the episode number.
    let c = compare(&runs, "reward_per_episode", &dir.join("rpe.png")).unwrap();
    assert_eq!((c.runs[0].points, c.runs[0].last), (3, (3.0, 3.0)));
    assert_eq!((c.runs[1].points, c.runs[1].best), (2, (1.0, 3.0)));

    let e = compare(&runs, "nope", &dir.join("x.png"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no series `nope`") && e.contains("eval_return_mean"),
        "{e}"
    );
    let missing = vec![parse_run(dir.join("absent").to_str().unwrap())];
    let e = compare(&missing, "eval_return_mean", &dir.join("x.png"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no metrics.jsonl"), "{e}");
    assert!(compare(&[], "eval_return_mean", &dir.join("x.png")).is_err());
}

#[test]
fn seeds_runs_compare_as_their_mean_over_a_std_band() {
    // By hand: the x values both members have, their mean, ± the population std.
    let a = vec![(1.0, 1.0), (2.0, 3.0), (3.0, 5.0)];
    let b = vec![(1.0, 3.0), (2.0, 5.0)];
    let (mean, band) = mean_over_seeds(&[a.clone(), b.clone()]);
    assert_eq!(mean, [(1.0, 2.0), (2.0, 4.0)]);
    assert_eq!(band, [(1.0, 1.0, 3.0), (2.0, 3.0, 5.0)]);
    // Members whose points fall at different x (episodes end at different env steps): over
    // the range both cover, at every x either has, the other read off its line. b at 3 is
    // 4 + (8 − 4)/2 = 6; a at 2 is 1 + (5 − 1)/2 = 3; a ends at 3, so 4 is out.
    let a2 = vec![(1.0, 1.0), (3.0, 5.0)];
    let b2 = vec![(2.0, 4.0), (4.0, 8.0)];
    let (shifted, shifted_band) = mean_over_seeds(&[a2, b2]);
    assert_eq!(shifted, [(2.0, 3.5), (3.0, 5.5)]);
    assert_eq!(shifted_band, [(2.0, 3.0, 4.0), (3.0, 5.0, 6.0)]);
    // A repeated x (two episodes ending at one step) counts at its first point.
    let (repeated, _) = mean_over_seeds(&[
        vec![(1.0, 2.0), (1.0, 9.0), (2.0, 2.0)],
        vec![(1.0, 4.0), (2.0, 4.0)],
    ]);
    assert_eq!(repeated, [(1.0, 3.0), (2.0, 3.0)]);

    // The band is drawn in a light shade of the line's colour, inside the chart's range.
    let shade = PALETTE[0].map(|c| ((c as u16 + 3 * 255) / 4) as u8);
    let (with_band, r) = chart(
        "band",
        &[Series {
            name: "mean",
            points: &mean,
            band: &band,
        }],
    )
    .unwrap();
    assert_eq!((r.y_min, r.y_max), (1.0, 5.0), "band edges set the range");
    assert!(
        count(&with_band, shade, 0..400) > 1000,
        "the band is shaded"
    );
    let (without, _) = chart(
        "band",
        &[Series {
            name: "mean",
            points: &mean,
            band: &[],
        }],
    )
    .unwrap();
    assert_eq!(count(&without, shade, 0..400), 0);

    // `compare` takes a --seeds folder (seed-<s>/ members with checkpoints) as one line.
    let dir = Scratch::new("report_charts", "compare-seeds");
    let parent = dir.join("iql-seeds");
    for (seed, evals) in [
        (0, [(100, 4.0), (200, 6.0)]),
        (1, [(100, 2.0), (200, 10.0)]),
    ] {
        let member = parent.join(format!("seed-{seed}"));
        write_run(&member, &evals, &[1.0]);
        std::fs::create_dir_all(member.join("checkpoint")).unwrap();
        std::fs::write(member.join("checkpoint/train_state.json"), "{}").unwrap();
    }
    let single = dir.join("single");
    write_run(&single, &[(100, 1.0), (200, 2.0)], &[1.0]);
    let runs = vec![
        parse_run(&format!("iql={}", parent.display())),
        parse_run(single.to_str().unwrap()),
    ];
    let c = compare(&runs, "eval_return_mean", &dir.join("seeds.png")).unwrap();
    assert_eq!((c.runs[0].seeds, c.runs[1].seeds), (2, 1));
    assert_eq!(
        (c.runs[0].last, c.runs[0].best),
        ((200.0, 8.0), (200.0, 8.0))
    );
    assert!(c.table().render().contains("iql"));
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = compare(
        &[parse_run(empty.to_str().unwrap())],
        "eval_return_mean",
        &dir.join("x.png"),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("seed-<s>"), "{e}");
}

/// `draw_paths`: a reached episode's path is drawn green, a failed one's blue with a dark end
/// dot; the walls stay wall-coloured.
#[test]
fn evaluation_paths_are_coloured_by_outcome() {
    use subgoal::env::maze::MazeFrame;
    use subgoal::tour::{draw_paths, maze_picture, maze_pixel};
    let (grid, frame, goal) = maze_picture("antmaze-umaze").unwrap();
    assert!(maze_picture("hopper").is_none());
    // Along the top corridor (row 1: y = 0, x 0 → 8) and back along the bottom (y = 8).
    let top: Vec<[f64; 2]> = (0..=8).map(|x| [x as f64, 0.0]).collect();
    let bottom: Vec<[f64; 2]> = (0..=4).map(|x| [8.0 - x as f64, 8.0]).collect();
    let canvas = draw_paths(&grid, frame, &[top, bottom], &[true, false], goal);
    let px = maze_pixel(MazeFrame::ANTMAZE);
    let at = |xy: [f64; 2]| {
        let (x, y) = px(xy);
        canvas.pixel(x as usize, y as usize)
    };
    assert_eq!(at([5.5, 0.0]), [40, 150, 70], "reached: green");
    assert_eq!(at([6.5, 8.0]), [40, 90, 200], "failed: blue");
    assert_eq!(at([4.0, 8.0]), [20, 20, 60], "failed episode's end dot");
    assert_eq!(at([-4.0, -4.0]), [110, 80, 50], "a wall cell");
}

/// Every saved chart has an SVG twin: the same lines, the title and legend as text in their
/// own case (the PNG's bitmap font has capitals only), markup escaped.
#[test]
fn charts_are_saved_as_svg_beside_the_png() {
    use subgoal::report::plot::{Series, save_chart};
    let dir = std::env::temp_dir().join(format!("subgoal-svg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let a = [(0.0, 1.0), (1.0, 2.0), (2.0, 1.5)];
    let b = [(0.0, 0.5), (2.0, 3.0)];
    let png = dir.join("c.png");
    let range = save_chart(
        "Return <seed 0> & mean",
        &[
            Series {
                name: "iql b256",
                points: &a,
                band: &[],
            },
            Series {
                name: "BC",
                points: &b,
                band: &[],
            },
        ],
        &png,
    )
    .unwrap()
    .unwrap();
    assert_eq!(
        (range.x_min, range.x_max, range.y_min, range.y_max),
        (0.0, 2.0, 0.5, 3.0)
    );
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let svg = std::fs::read_to_string(dir.join("c.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    assert!(
        svg.contains(">Return &lt;seed 0&gt; &amp; mean</text>"),
        "{svg}"
    );
    assert!(svg.contains(">iql b256</text>") && svg.contains(">BC</text>"));
    // Both series' colours stroke lines: 2 + 1 segments, and a legend swatch each.
    let strokes = |c: &str| {
        svg.matches(&format!("stroke=\"{c}\" stroke-width=\"2\""))
            .count()
    };
    assert_eq!(strokes("#1f77b4"), 2);
    assert_eq!(strokes("#ff7f0e"), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Chart text keeps its case: a lower-case letter is drawn with its own glyph, not the
/// capital's (the bitmap font has both).
#[test]
fn chart_text_keeps_lower_case() {
    use subgoal::report::canvas::Canvas;
    let draw = |t: &str| {
        let mut c = Canvas::new(12, 9, [255, 255, 255]);
        c.text(1, 1, t, 1, [0, 0, 0]);
        (0..9)
            .flat_map(|y| (0..12).map(move |x| (x, y)))
            .map(|(x, y)| c.pixel(x, y))
            .collect::<Vec<_>>()
    };
    for (lower, upper) in [("a", "A"), ("e", "E"), ("s", "S"), ("q", "Q")] {
        assert_ne!(draw(lower), draw(upper), "{lower} vs {upper}");
        assert_ne!(draw(lower), draw("?"), "{lower} has a glyph");
    }
    // x-height letters leave the top row empty; ascenders reach it.
    let top_row = |t: &str| draw(t)[12..24].iter().any(|&p| p == [0, 0, 0]);
    assert!(!top_row("a") && top_row("b") && top_row("l"));
}

/// The legend goes to the corner that hides the fewest points of the lines: the top left when
/// the lines rise (they start bottom left, end top right), elsewhere when they fill it.
#[test]
fn the_legend_avoids_the_lines() {
    use subgoal::report::plot::{Series, chart_svg};
    let legend_x = |a: &[(f64, f64)], b: &[(f64, f64)]| -> f64 {
        let (svg, _) = chart_svg(
            "t",
            &[
                Series {
                    name: "one",
                    points: a,
                    band: &[],
                },
                Series {
                    name: "two",
                    points: b,
                    band: &[],
                },
            ],
        )
        .unwrap();
        let at = svg.find(">one</text>").unwrap();
        let tag = &svg[svg[..at].rfind("<text").unwrap()..at];
        let x = tag.split("x=\"").nth(1).unwrap().split('"').next().unwrap();
        x.parse().unwrap()
    };
    let rising = [(0.0, 0.0), (1.0, 1.0)];
    // Rising lines leave the top left free.
    assert!(legend_x(&rising, &rising) < 200.0);
    // Lines up the left edge (the range reaching x = 1 mid-height, away from the corners)
    // push the legend to the right.
    let left = [(0.0, 0.0), (0.05, 1.0), (1.0, 0.5)];
    let left2 = [(0.1, 1.0), (0.1, 0.0)];
    assert!(legend_x(&left, &left2) > 300.0);
}

//! End-to-end tests of the public API: rendering (colours, text, skipped points, log axes),
//! errors and saving.

use image::{Rgb, RgbImage};
use plot::style::{series_color, BACKGROUND, LEGEND_BORDER};
use plot::{render, save_png, Chart, Series};

/// Pixels of exactly `color` in rows `rows` of `img`.
fn count_rows(img: &RgbImage, rows: std::ops::Range<u32>, color: Rgb<u8>) -> usize {
    rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
        .filter(|&(x, y)| *img.get_pixel(x, y) == color)
        .count()
}

/// Pixels of exactly `color` anywhere in `img`.
fn count(img: &RgbImage, color: Rgb<u8>) -> usize {
    count_rows(img, 0..img.height(), color)
}

/// Dark pixels (text, not grid) in the middle third of the top 16 rows.
fn dark_in_top_centre(img: &RgbImage) -> usize {
    let (w, h) = img.dimensions();
    (0..16.min(h))
        .flat_map(|y| (w / 3..2 * w / 3).map(move |x| (x, y)))
        .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 128))
        .count()
}

/// A flat series at y = 0.25 plus a ramp from 0 to 1 that fixes the y range to [0, 1].
fn flat_chart() -> Chart {
    Chart::new("flat", "step", "loss")
        .with_series(Series::new(
            "flat",
            (0..=10).map(|i| (f64::from(i), 0.25)).collect(),
        ))
        .with_series(Series::new("ramp", vec![(0.0, 0.0), (10.0, 1.0)]))
}

#[test]
fn a_chart_has_its_size_a_white_ground_and_each_series_in_its_colour() {
    let img = render(&flat_chart(), 640, 400).unwrap();
    assert_eq!(img.dimensions(), (640, 400));
    assert_eq!(*img.get_pixel(0, 0), BACKGROUND);
    assert!(count(&img, BACKGROUND) > 640 * 400 / 2);
    for i in 0..2 {
        assert!(count(&img, series_color(i)) > 100, "series {i}");
    }
    // A legend is drawn (its frame), since the series have names.
    assert!(count(&img, LEGEND_BORDER) > 50);
}

#[test]
fn distinct_series_get_distinct_colours() {
    let series = (0..3)
        .map(|i| {
            let y0 = f64::from(i);
            Series::new(format!("s{i}"), vec![(0.0, y0), (1.0, y0 + 0.5)])
        })
        .collect();
    let chart = Chart {
        series,
        ..Chart::default()
    };
    let img = render(&chart, 320, 240).unwrap();
    for i in 0..3 {
        assert!(count(&img, series_color(i)) > 20, "series {i}");
    }
}

#[test]
fn the_title_is_drawn_above_and_unnamed_series_have_no_legend() {
    let titled = render(&flat_chart(), 400, 300).unwrap();
    let mut bare = flat_chart();
    bare.title.clear();
    for s in &mut bare.series {
        s.name.clear();
    }
    let untitled = render(&bare, 400, 300).unwrap();
    // The title's dark text sits centred in the top band; without a title that band holds at
    // most light grid lines.
    let (with, without) = (dark_in_top_centre(&titled), dark_in_top_centre(&untitled));
    assert!(with > 20 && without == 0, "{with} vs {without}");
    // (Antialiased text may hit the frame colour in a few pixels.)
    assert!(count(&untitled, LEGEND_BORDER) < 10);
    // Overlong text is clipped, not fatal.
    let long = Chart {
        title: "x".repeat(500),
        x_label: "y".repeat(300),
        y_label: "z".repeat(300),
        ..flat_chart()
    };
    render(&long, 320, 240).unwrap();
}

#[test]
fn non_finite_points_are_skipped() {
    let chart = Chart {
        title: "nan".into(),
        series: vec![Series::new(
            "loss",
            vec![
                (0.0, 1.0),
                (1.0, f64::NAN),
                (2.0, f64::INFINITY),
                (f64::NEG_INFINITY, 2.0),
                (3.0, 3.0),
            ],
        )],
        ..Chart::default()
    };
    let img = render(&chart, 320, 240).unwrap();
    // The line joins the finite neighbours (0, 1) and (3, 3) across the gap.
    assert!(count(&img, series_color(0)) > 50);
}

#[test]
fn single_point_and_constant_series_render() {
    let one = Chart {
        series: vec![Series::new("p", vec![(5.0, 5.0)])],
        ..Chart::default()
    };
    let img = render(&one, 200, 150).unwrap();
    assert!(count(&img, series_color(0)) > 0);
    let flat = Chart {
        series: vec![Series::new("c", vec![(0.0, 2.0), (9.0, 2.0)])],
        ..Chart::default()
    };
    let img = render(&flat, 200, 150).unwrap();
    assert!(count(&img, series_color(0)) > 20);
}

#[test]
fn log_y_skips_non_positive_values_and_spans_wide_ranges() {
    let chart = Chart {
        title: "log".into(),
        series: vec![Series::new(
            "loss",
            vec![(0.0, 1.0), (1.0, 0.1), (2.0, 0.0), (3.0, -1.0), (4.0, 0.01)],
        )],
        log_y: true,
        ..Chart::default()
    };
    let img = render(&chart, 400, 300).unwrap();
    assert!(count(&img, series_color(0)) > 50);
    let wide = Chart {
        series: vec![Series::new("w", vec![(0.0, 1e-12), (1.0, 1e12)])],
        log_y: true,
        ..Chart::default()
    };
    let img = render(&wide, 300, 200).unwrap();
    assert!(count(&img, series_color(0)) > 20);
}

#[test]
fn charts_without_plottable_points_are_errors_naming_the_title() {
    let empty = Chart::new("empty run", "step", "loss");
    let err = render(&empty, 400, 300).unwrap_err().to_string();
    assert!(err.contains("empty run"), "{err}");

    let nan = Chart::new("nan run", "", "").with_series(Series::new(
        "loss",
        vec![(0.0, f64::NAN), (f64::INFINITY, 1.0)],
    ));
    let err = render(&nan, 400, 300).unwrap_err().to_string();
    assert!(err.contains("nan run"), "{err}");

    let mut log = Chart::new("log run", "", "")
        .with_series(Series::new("loss", vec![(0.0, 0.0), (1.0, -3.0)]));
    log.log_y = true;
    let err = render(&log, 400, 300).unwrap_err().to_string();
    assert!(err.contains("log run") && err.contains("y > 0"), "{err}");
}

#[test]
fn too_small_images_are_errors() {
    let chart = flat_chart();
    for (w, h) in [
        (0, 0),
        (10, 10),
        (40, 300),
        (400, 40),
        (1, 1000),
        (119, 400),
    ] {
        let err = render(&chart, w, h).unwrap_err().to_string();
        assert!(err.contains("too small"), "{w}x{h}: {err}");
        assert!(err.contains("flat"), "{w}x{h}: {err}");
    }
    assert!(render(&chart, 100_000, 10).is_err());
    // A small but sufficient size works.
    render(&chart, 160, 120).unwrap();
}

#[test]
fn save_png_writes_a_decodable_png_atomically() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("loss.png");
    let chart = flat_chart();
    save_png(&chart, 320, 200, &path).unwrap();
    // Overwriting an existing file also works.
    save_png(&chart, 321, 201, &path).unwrap();

    let decoded = image::open(&path).unwrap().to_rgb8();
    assert_eq!(decoded.dimensions(), (321, 201));
    assert_eq!(decoded, render(&chart, 321, 201).unwrap());

    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["loss.png".to_string()]);
}

#[test]
fn save_png_errors_name_the_path_and_leave_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-dir").join("loss.png");
    let err = format!(
        "{:#}",
        save_png(&flat_chart(), 320, 200, &missing).unwrap_err()
    );
    assert!(err.contains(&missing.display().to_string()), "{err}");

    let path = dir.path().join("empty.png");
    let err = format!(
        "{:#}",
        save_png(&Chart::default(), 320, 200, &path).unwrap_err()
    );
    assert!(err.contains(&path.display().to_string()), "{err}");

    // Renaming onto a directory fails after the temp file was written: it is cleaned up.
    let target = dir.path().join("occupied");
    std::fs::create_dir(&target).unwrap();
    std::fs::write(target.join("keep"), b"x").unwrap();
    let err = format!(
        "{:#}",
        save_png(&flat_chart(), 320, 200, &target).unwrap_err()
    );
    assert!(err.contains(&target.display().to_string()), "{err}");
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, vec!["occupied".to_string()]);
}

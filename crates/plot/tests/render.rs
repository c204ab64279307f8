//! End-to-end tests of the public API: rendering, layout mapping, text, errors and saving.

use image::{Rgb, RgbImage};
use plot::style::{series_color, BACKGROUND, TEXT};
use plot::{render, save_png, Chart, Layout, Rect, Series};

/// Pixels of exactly `color` inside `rect`.
fn count_in(img: &RgbImage, rect: &Rect, color: Rgb<u8>) -> usize {
    let area = rect.intersect(&Rect::of_image(img));
    let mut n = 0;
    for y in area.y..area.bottom() {
        for x in area.x..area.right() {
            if *img.get_pixel(x as u32, y as u32) == color {
                n += 1;
            }
        }
    }
    n
}

/// Pixels inside `rect` that differ from the background.
fn ink_in(img: &RgbImage, rect: &Rect) -> usize {
    let area = rect.intersect(&Rect::of_image(img));
    let mut n = 0;
    for y in area.y..area.bottom() {
        for x in area.x..area.right() {
            if *img.get_pixel(x as u32, y as u32) != BACKGROUND {
                n += 1;
            }
        }
    }
    n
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
fn horizontal_series_lands_on_the_predicted_row() {
    let chart = flat_chart();
    let (w, h) = (400, 300);
    let layout = Layout::compute(&chart, w, h).unwrap();
    assert_eq!((layout.y.lo, layout.y.hi), (0.0, 1.0));
    assert_eq!((layout.x.lo, layout.x.hi), (0.0, 10.0));

    // The mapping, spelled out independently of the renderer: y = 0 is the bottom row of
    // the plot area, y = 1 the top row.
    let p = layout.plot;
    let expected = p.y as f64 + (p.h - 1) as f64 * (1.0 - 0.25);
    let predicted = layout.y_to_px(0.25).unwrap();
    assert!(
        (predicted - expected).abs() < 1e-9,
        "{predicted} vs {expected}"
    );
    let row = predicted.round() as i64;

    let img = render(&chart, w, h).unwrap();
    assert_eq!(img.dimensions(), (w, h));
    let flat = series_color(0);
    let legend = layout.legend.expect("named series get a legend");

    // Most of the row is the flat series' colour (the ramp crosses it once).
    let on_row = (0..2)
        .map(|d| count_in(&img, &Rect::new(p.x, row + d, p.w, 1), flat))
        .max()
        .unwrap();
    assert!(on_row as i64 > p.w * 3 / 4, "only {on_row} of {} px", p.w);

    // Nowhere else (outside the legend swatch) does that colour appear.
    for (x, y, px) in img.enumerate_pixels() {
        let (x, y) = (i64::from(x), i64::from(y));
        if *px == flat && !legend.contains(x, y) {
            assert!((y - row).abs() <= 2, "flat colour at ({x},{y}), row {row}");
        }
    }
}

#[test]
fn ramp_series_follows_the_axis_mapping() {
    let chart = flat_chart();
    let layout = Layout::compute(&chart, 400, 300).unwrap();
    let img = render(&chart, 400, 300).unwrap();
    let ramp = series_color(1);
    let legend = layout.legend.unwrap();
    let mut checked = 0;
    for x in [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0] {
        let cx = layout.x_to_px(x).unwrap().round() as i64;
        let cy = layout.y_to_px(x / 10.0).unwrap().round() as i64;
        let near = Rect::new(cx - 2, cy - 2, 5, 5);
        if !legend.intersect(&near).is_empty() {
            continue; // The legend box is drawn over the data.
        }
        assert!(count_in(&img, &near, ramp) > 0, "ramp missing near x={x}");
        checked += 1;
    }
    assert!(checked >= 5);
}

#[test]
fn title_and_legend_text_draw_ink_in_their_boxes() {
    let chart = flat_chart();
    let layout = Layout::compute(&chart, 400, 300).unwrap();
    let img = render(&chart, 400, 300).unwrap();

    let title = layout.title.expect("title box");
    assert!(count_in(&img, &title, TEXT) > 0);
    // Title is above the plot area and does not overlap it.
    assert!(title.bottom() <= layout.plot.y);

    let legend = layout.legend.unwrap();
    assert!(
        layout.plot.intersect(&legend) == legend,
        "legend inside plot"
    );
    let inner = legend.inset(2);
    assert!(count_in(&img, &inner, TEXT) > 0, "legend names");
    assert!(count_in(&img, &inner, series_color(0)) > 0, "first swatch");
    assert!(count_in(&img, &inner, series_color(1)) > 0, "second swatch");

    for b in [layout.x_label.unwrap(), layout.y_label.unwrap()] {
        assert!(count_in(&img, &b, TEXT) > 0, "axis label {b:?}");
    }

    // More text means more ink in the same box.
    let mut longer = chart.clone();
    longer.title = "flat flat flat".into();
    let l2 = Layout::compute(&longer, 400, 300).unwrap();
    let img2 = render(&longer, 400, 300).unwrap();
    assert!(count_in(&img2, &l2.title.unwrap(), TEXT) > count_in(&img, &title, TEXT));
}

#[test]
fn empty_labels_and_names_leave_no_boxes() {
    let chart = Chart {
        series: vec![Series::new("", vec![(0.0, 1.0), (1.0, 2.0)])],
        ..Chart::default()
    };
    let layout = Layout::compute(&chart, 300, 200).unwrap();
    assert!(layout.title.is_none() && layout.legend.is_none());
    assert!(layout.x_label.is_none() && layout.y_label.is_none());
    let img = render(&chart, 300, 200).unwrap();
    // The strip above the plot is blank without a title.
    let strip = Rect::new(0, 0, 300, layout.plot.y - layout.pad);
    assert_eq!(ink_in(&img, &strip), 0);
}

#[test]
fn overlong_text_is_clipped_not_fatal() {
    let long = "a very long title that cannot possibly fit ".repeat(50);
    let chart = Chart {
        title: long.clone(),
        x_label: long.clone(),
        y_label: long.clone(),
        series: vec![Series::new(long, vec![(0.0, 1.0), (1.0, 2.0)])],
        log_y: false,
    };
    let layout = Layout::compute(&chart, 200, 150).unwrap();
    let full = Rect::new(0, 0, 200, 150);
    for b in [layout.title, layout.x_label, layout.y_label]
        .into_iter()
        .flatten()
    {
        assert_eq!(b.intersect(&full), b, "{b:?} leaves the image");
    }
    if let Some(legend) = layout.legend {
        assert_eq!(layout.plot.intersect(&legend), legend);
    }
    let img = render(&chart, 200, 150).unwrap();
    assert_eq!(img.dimensions(), (200, 150));
    // Non-ASCII text falls back to '?' glyphs instead of failing.
    let mut odd = chart.clone();
    odd.title = "loss \u{2014} \u{1f600}".into();
    render(&odd, 200, 150).unwrap();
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
    let layout = Layout::compute(&chart, 320, 240).unwrap();
    let img = render(&chart, 320, 240).unwrap();
    for i in 0..3 {
        assert!(
            count_in(&img, &layout.plot, series_color(i)) > 20,
            "series {i}"
        );
    }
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
    let layout = Layout::compute(&chart, 320, 240).unwrap();
    assert!(layout.y.lo <= 1.0 && layout.y.hi >= 3.0 && layout.y.hi < 10.0);
    assert!(layout.x.lo <= 0.0 && layout.x.hi >= 3.0 && layout.x.hi < 10.0);
    let img = render(&chart, 320, 240).unwrap();
    // The line joins the finite neighbours (0, 1) and (3, 3) across the gap.
    let (cx, cy) = (
        layout.x_to_px(1.5).unwrap().round() as i64,
        layout.y_to_px(2.0).unwrap().round() as i64,
    );
    assert!(count_in(&img, &Rect::new(cx - 2, cy - 2, 5, 5), series_color(0)) > 0);
}

#[test]
fn single_point_and_constant_series_render() {
    let one = Chart {
        series: vec![Series::new("p", vec![(5.0, 5.0)])],
        ..Chart::default()
    };
    let layout = Layout::compute(&one, 200, 150).unwrap();
    assert!(layout.x.lo < 5.0 && layout.x.hi > 5.0);
    assert!(layout.y.lo < 5.0 && layout.y.hi > 5.0);
    let img = render(&one, 200, 150).unwrap();
    assert!(count_in(&img, &layout.plot, series_color(0)) > 0);
}

#[test]
fn log_y_uses_decade_ticks_and_skips_non_positive_values() {
    let chart = Chart {
        title: "log".into(),
        series: vec![Series::new(
            "loss",
            vec![(0.0, 1.0), (1.0, 0.1), (2.0, 0.0), (3.0, -1.0), (4.0, 0.01)],
        )],
        log_y: true,
        ..Chart::default()
    };
    let layout = Layout::compute(&chart, 400, 300).unwrap();
    assert!(layout.y.log);
    assert_eq!(layout.y.ticks, vec![-2.0, -1.0, 0.0]);
    assert_eq!(layout.y.labels, vec!["0.01", "0.1", "1"]);
    // 0.1 sits halfway between 0.01 and 1 on a log axis.
    let (a, b, c) = (
        layout.y_to_px(0.01).unwrap(),
        layout.y_to_px(0.1).unwrap(),
        layout.y_to_px(1.0).unwrap(),
    );
    assert!((b - (a + c) / 2.0).abs() < 1e-9);
    assert!(layout.y_to_px(0.0).is_none() && layout.y_to_px(-1.0).is_none());
    let img = render(&chart, 400, 300).unwrap();
    let (cx, cy) = (
        layout.x_to_px(1.0).unwrap().round() as i64,
        b.round() as i64,
    );
    assert!(count_in(&img, &Rect::new(cx - 2, cy - 2, 5, 5), series_color(0)) > 0);

    // Wide ranges still get powers of ten, just not every decade.
    let wide = Chart {
        series: vec![Series::new("w", vec![(0.0, 1e-12), (1.0, 1e12)])],
        log_y: true,
        ..Chart::default()
    };
    let l = Layout::compute(&wide, 300, 200).unwrap();
    assert!(l.y.ticks.len() >= 2 && l.y.ticks.len() <= 10);
    assert!(l.y.ticks.iter().all(|t| t.fract() == 0.0));
    assert!(l.y.lo <= -12.0 && l.y.hi >= 12.0);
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
    for (w, h) in [(0, 0), (10, 10), (40, 300), (400, 40), (1, 1000)] {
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

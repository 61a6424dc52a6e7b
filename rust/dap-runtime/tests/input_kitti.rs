//! KITTI-layout folder input: the committed fabricated sequences, stamps, validation errors,
//! and (when present) the real KITTI IMU files of ../shared/kitti (MATLAB-written, zlib).

mod input_common;

use std::path::{Path, PathBuf};

use dap_runtime::input::kitti_dir::{imu_time, seconds_to_ns};
use dap_runtime::input::{mat, Event, EventKind, InputError, KittiOptions, KittiSource};
use input_common::{fixture, scratch};

fn open(root: &Path, name: &str) -> Result<KittiSource, InputError> {
    KittiSource::open(root, name, &KittiOptions::default())
}

#[test]
fn fixture_sequence_00() {
    let src = open(&fixture("kitti"), "00").expect("open");
    assert_eq!((src.num_frames(), src.imu.len(), src.image_paths.len()), (12, 111, 12));
    let gnss = src.gnss.as_ref().expect("gnss");
    assert!(gnss[4][0].is_nan() && gnss[5][2].is_nan() && gnss[3][0].is_finite());
    let events: Vec<Event> = src.events().collect::<Result<_, _>>().expect("events");
    assert_eq!(events.len(), 111 + 12 + 12);
    // order: stamps non-decreasing, ties IMU < GNSS < image; frame k's three events share t_k
    for w in events.windows(2) {
        assert!((w[0].stamp_ns(), w[0].kind()) < (w[1].stamp_ns(), w[1].kind()));
    }
    let images: Vec<&Event> = events.iter().filter(|e| e.kind() == EventKind::Image).collect();
    for (k, e) in images.iter().enumerate() {
        assert_eq!(e.stamp_ns(), seconds_to_ns(src.times[k]));
        let Event::Image { data, .. } = e else { unreachable!() };
        assert_eq!(data, &std::fs::read(&src.image_paths[k]).expect("png"));
    }
    let imu: Vec<&Event> = events.iter().filter(|e| e.kind() == EventKind::Imu).collect();
    for (n, e) in imu.iter().enumerate() {
        if n % 10 == 0 {
            assert_eq!(e.stamp_ns(), src.frame_stamp_ns(n / 10), "sample {n} shares its frame's stamp");
        }
        let Event::Imu { accel, gyro, .. } = e else { unreachable!() };
        assert_eq!([accel[0], accel[1], accel[2], gyro[0], gyro[1], gyro[2]], src.imu[n]);
    }
    // interpolated stamps: sample 10k + r at t_k + r (t_(k+1) - t_k) / 10
    let t = &src.times;
    assert_eq!(imu_time(t, 37), t[3] + (7.0 * (t[4] - t[3])) / 10.0);
    assert_eq!(imu_time(t, 110), t[11]);
    let gnss_events: Vec<bool> = events.iter().filter(|e| e.kind() == EventKind::Gnss).map(Event::is_gnss_outage).collect();
    assert_eq!(gnss_events.iter().filter(|&&o| o).count(), 2);
}

#[test]
fn delay_max_frames_and_sequence_dir() {
    let opts = KittiOptions { imu_delay_ns: 25_000_000, max_frames: Some(3) };
    let src = KittiSource::open_sequence_dir(&fixture("kitti/sequences/00"), &opts).expect("sequence dir");
    assert_eq!((src.name.as_str(), src.num_frames(), src.imu.len()), ("00", 3, 21));
    let plain = open(&fixture("kitti"), "00").expect("plain");
    for n in 0..21 {
        assert_eq!(src.imu_stamp_ns(n), plain.imu_stamp_ns(n) + 25_000_000);
    }
    assert_eq!(src.events().count(), 21 + 3 + 3);
    assert!(KittiSource::open_sequence_dir(&fixture("kitti"), &KittiOptions::default()).is_err());
    let bad = KittiOptions { max_frames: Some(1), ..Default::default() };
    assert!(KittiSource::open(&fixture("kitti"), "00", &bad).is_err());
}

#[test]
fn sequence_01_compressed_mat_without_gnss() {
    let src = open(&fixture("kitti"), "01").expect("open");
    assert!(src.gnss.is_none());
    assert_eq!((src.num_frames(), src.imu.len()), (4, 31));
    let text = std::fs::read_to_string(fixture("kitti_01_imu.txt")).expect("reference");
    let reference: Vec<Vec<f64>> =
        text.lines().map(|l| l.split_whitespace().map(|v| v.parse().expect("number")).collect()).collect();
    assert_eq!(reference.len(), 31);
    for (row, want) in src.imu.iter().zip(&reference) {
        assert_eq!(&row[..], &want[..], "zlib-compressed v5 matrix reads exactly");
    }
    assert_eq!(src.events().filter(|e| matches!(e, Ok(Event::Gnss { .. }))).count(), 0);
    let vars = mat::list_variables(&std::fs::read(fixture("kitti/imus/01.mat")).expect("mat")).expect("list");
    assert_eq!(vars.len(), 1);
    assert_eq!((vars[0].name.as_str(), vars[0].class.as_str(), vars[0].dims.as_slice()), ("imu_data_interp", "double", &[31, 6][..]));
}

// ---------------------------------------------------------------------------------------
// validation: a broken copy of the fixture per case

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).expect("mkdir");
    for entry in std::fs::read_dir(src).expect("read_dir") {
        let entry = entry.expect("entry");
        let to = dst.join(entry.file_name());
        if entry.path().is_dir() {
            copy_dir(&entry.path(), &to);
        } else {
            std::fs::copy(entry.path(), &to).expect("copy");
        }
    }
}

fn broken(test: &str, edit: impl FnOnce(&Path)) -> (PathBuf, String) {
    let dir = scratch(test);
    let root = dir.join("kitti");
    copy_dir(&fixture("kitti"), &root);
    edit(&root);
    let err = match open(&root, "00") {
        Ok(_) => panic!("{test}: opened"),
        Err(e) => e.to_string(),
    };
    let _ = std::fs::remove_dir_all(&dir);
    (root, err)
}

fn rewrite(path: &Path, f: impl FnOnce(String) -> String) {
    let text = std::fs::read_to_string(path).expect("read");
    std::fs::write(path, f(text)).expect("write");
}

#[test]
fn validation_errors_name_the_file_and_line() {
    let times = |r: &Path| r.join("sequences/00/times.txt");
    let (_, e) = broken("no_times", |r| std::fs::remove_file(times(r)).expect("rm"));
    assert!(e.contains("times.txt") && e.contains("missing times file"), "{e}");
    let (_, e) = broken("decreasing", |r| {
        rewrite(&times(r), |t| {
            let mut l: Vec<String> = t.lines().map(String::from).collect();
            l.swap(3, 4);
            l.join("\n") + "\n"
        })
    });
    assert!(e.contains("times.txt:5: times must be strictly increasing"), "{e}");
    let (_, e) = broken("blank_inside", |r| rewrite(&times(r), |t| t.replacen('\n', "\n\n", 1)));
    assert!(e.contains("times.txt:2: expected 1 numbers, found 0"), "{e}");
    let (_, e) = broken("not_a_number", |r| rewrite(&times(r), |t| t.replacen("0.0", "zero", 1)));
    assert!(e.contains("times.txt:1: not a number"), "{e}");
    // trailing blank lines are fine
    let dir = scratch("trailing");
    let root = dir.join("kitti");
    copy_dir(&fixture("kitti"), &root);
    rewrite(&times(&root), |t| t + "\n\n");
    assert!(open(&root, "00").is_ok());
    let _ = std::fs::remove_dir_all(&dir);

    let gnss = |r: &Path| r.join("gnss/00.txt");
    let (_, e) = broken("gnss_partial_nan", |r| {
        rewrite(&gnss(r), |t| {
            let mut l: Vec<String> = t.lines().map(String::from).collect();
            l[2] = "nan 8.4 100.0".into();
            l.join("\n") + "\n"
        })
    });
    assert!(e.contains("00.txt:3: non-finite value"), "{e}");
    let (_, e) = broken("gnss_short", |r| {
        rewrite(&gnss(r), |t| t.lines().take(11).collect::<Vec<_>>().join("\n") + "\n")
    });
    assert!(e.contains("11 GNSS fixes but 12 frames"), "{e}");
    let (_, e) = broken("gnss_columns", |r| rewrite(&gnss(r), |t| t.replacen('\n', " 1\n", 1)));
    assert!(e.contains("00.txt:1: expected 3 numbers, found 4"), "{e}");

    let (_, e) = broken("no_imu", |r| std::fs::remove_file(r.join("imus/00.mat")).expect("rm"));
    assert!(e.contains("00.mat: missing IMU file"), "{e}");
    let (_, e) = broken("imu_rows", |r| std::fs::copy(r.join("imus/01.mat"), r.join("imus/00.mat")).map(|_| ()).expect("cp"));
    assert!(e.contains("31 IMU rows, expected (frames-1)*10+1 = 111"), "{e}");
    let (_, e) = broken("imu_garbage", |r| std::fs::write(r.join("imus/00.mat"), vec![7u8; 300]).expect("write"));
    assert!(e.contains("00.mat: not a readable MATLAB file"), "{e}");
    let (_, e) = broken("imu_truncated", |r| {
        let p = r.join("imus/00.mat");
        let b = std::fs::read(&p).expect("read");
        std::fs::write(&p, &b[..b.len() / 2]).expect("write")
    });
    assert!(e.contains("truncated"), "{e}");

    let (_, e) = broken("no_image", |r| std::fs::remove_file(r.join("sequences/00/image_2/000007.png")).expect("rm"));
    assert!(e.contains("000007.png: missing image (sequence has 12 frames)"), "{e}");
    let (_, e) = broken("extra_image", |r| {
        std::fs::copy(r.join("sequences/00/image_2/000000.png"), r.join("sequences/00/image_2/000012.png")).map(|_| ()).expect("cp")
    });
    assert!(e.contains("13 images but 12 frames"), "{e}");
    let (_, e) = broken("no_image_dir", |r| std::fs::remove_dir_all(r.join("sequences/00/image_2")).expect("rm"));
    assert!(e.contains("missing image directory"), "{e}");
}

#[test]
fn image_removed_while_streaming_is_an_error_not_a_panic() {
    let dir = scratch("vanish");
    let root = dir.join("kitti");
    copy_dir(&fixture("kitti"), &root);
    let src = open(&root, "00").expect("open");
    std::fs::remove_file(root.join("sequences/00/image_2/000002.png")).expect("rm");
    let results: Vec<_> = src.events().collect();
    let last = results.last().expect("some events");
    assert!(matches!(last, Err(InputError::Io { .. })), "stops at the missing image");
    assert_eq!(results.iter().filter(|r| matches!(r, Ok(Event::Image { .. }))).count(), 2);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The real KITTI IMU files (MATLAB-written, zlib-compressed v5), when ../shared/kitti or
/// DAP_KITTI_ROOT is present; skipped otherwise.
#[test]
fn real_kitti_imu_mat_when_available() {
    let root = std::env::var_os("DAP_KITTI_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/kitti"));
    let path = root.join("imus/04.mat");
    let Ok(bytes) = std::fs::read(&path) else {
        dap_runtime::test_support::skip("input_kitti::real_kitti_imu_mat_when_available", &format!("{} not present (set DAP_KITTI_ROOT)", path.display()));
        return;
    };
    let m = mat::read_matrix(&bytes, "imu_data_interp").expect("real KITTI mat");
    assert_eq!((m.rows, m.cols), (2701, 6));
    // values as scipy.io.loadmat reads them
    assert_eq!(
        m.row(0).expect("row 0"),
        &[0.20810390812264956, 0.41303279927602876, 9.614628866986369, 0.006142737506342052, 0.010264958986143945, 0.0014131346291879356]
    );
    assert_eq!(
        m.row(1234).expect("row 1234"),
        &[0.02596629717887171, 0.6527648232439776, 9.613179250401611, -0.02090196818034731, -0.008659166136249771, 0.003167723801839664]
    );
    assert_eq!(
        m.row(2700).expect("last row"),
        &[0.13261378477447308, 0.24682905736950964, 9.925140544913242, -0.003460528171223186, -0.00025663939803095045, -0.002739071712908763]
    );
    assert!(m.data.iter().all(|v| v.is_finite()));
    // the whole real sequence when its times are there too (no images: only the IMU and times)
    let times = root.join("sequences/04/times.txt");
    if let Ok(text) = std::fs::read_to_string(times) {
        assert_eq!(text.lines().filter(|l| !l.trim().is_empty()).count(), 271);
    }
}

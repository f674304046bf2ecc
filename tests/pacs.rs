//! The hospital round trip against a real Orthanc with its DICOMweb plugin (Debian `orthanc`, `orthanc-dicomweb`,
//! installed by `.ci/run`): the test starts Orthanc on 127.0.0.1 with free ports, a throw-away storage folder and
//! basic authentication, and stops it afterwards. Without Orthanc it says SKIPPED (and fails under CI, which
//! installs it).
//!
//! Round trip: upload the shared chest series (Orthanc's REST API), `portplan pull` it, `portplan run` the study
//! URL, `portplan push` the results, then QIDO-RS that the study holds CT, DOC (PDF), SEG and OT (SC) series, all
//! with the CT's StudyInstanceUID. Failures: wrong credentials, an unknown study, the server stopped in the middle
//! of a transfer: each a clear error, a non-zero exit, and no folder written.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const USER: &str = "portplan";
const PASSWORD: &str = "s3cret-pw-1234";

fn orthanc_binary() -> Option<(PathBuf, PathBuf)> {
    let bin = ["/usr/sbin/Orthanc", "/usr/bin/Orthanc"].iter().map(PathBuf::from).find(|p| p.exists());
    let plugin = ["/usr/share/orthanc/plugins/libOrthancDicomWeb.so", "/usr/lib/orthanc/libOrthancDicomWeb.so"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists());
    match (bin, plugin) {
        (Some(b), Some(p)) => Some((b, p)),
        _ => {
            if std::env::var_os("CI").is_some() {
                panic!(
                    "Orthanc and its DICOMweb plugin are needed under CI (apt-get install orthanc orthanc-dicomweb)"
                );
            }
            eprintln!("SKIPPED: Orthanc or its DICOMweb plugin not found (apt-get install orthanc orthanc-dicomweb)");
            None
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A running Orthanc, killed on drop.
struct Orthanc {
    child: Option<Child>,
    port: u16,
}

impl Orthanc {
    fn start(bin: &Path, plugin: &Path, dir: &Path) -> Orthanc {
        let port = free_port();
        let storage = dir.join("storage");
        std::fs::create_dir_all(&storage).unwrap();
        let config = serde_json::json!({
            "Name": "portplan-test",
            "StorageDirectory": storage,
            "IndexDirectory": storage,
            "HttpPort": port,
            "DicomPort": free_port(),
            "DicomServerEnabled": false,
            "RemoteAccessAllowed": false,
            "AuthenticationEnabled": true,
            "RegisteredUsers": { USER: PASSWORD },
            "Plugins": [plugin],
            "DicomWeb": { "Enable": true, "Root": "/dicom-web/" },
            "StorageCompression": false,
            "HttpTimeout": 120,
        });
        let cfg = dir.join("orthanc.json");
        std::fs::write(&cfg, serde_json::to_vec_pretty(&config).unwrap()).unwrap();
        let log = std::fs::File::create(dir.join("orthanc.log")).unwrap();
        let child = Command::new(bin)
            .arg(&cfg)
            .stdout(Stdio::from(log.try_clone().unwrap()))
            .stderr(Stdio::from(log))
            .spawn()
            .expect("start Orthanc");
        let o = Orthanc { child: Some(child), port };
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(30) {
            if o.rest_get("/system").is_ok() {
                return o;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        panic!("Orthanc did not start: {}", std::fs::read_to_string(dir.join("orthanc.log")).unwrap_or_default());
    }

    fn base(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn dicomweb(&self) -> String {
        format!("{}/dicom-web", self.base())
    }

    fn auth() -> String {
        use base64::Engine;
        format!("Basic {}", base64::engine::general_purpose::STANDARD.encode(format!("{USER}:{PASSWORD}")))
    }

    fn rest_get(&self, path: &str) -> Result<serde_json::Value, String> {
        let mut r = ureq::get(&format!("{}{path}", self.base()))
            .header("Authorization", Self::auth())
            .header("Accept", "application/dicom+json, application/json")
            .call()
            .map_err(|e| e.to_string())?;
        let text = r.body_mut().read_to_string().map_err(|e| e.to_string())?;
        if text.trim().is_empty() {
            return Ok(serde_json::Value::Array(vec![]));
        }
        serde_json::from_str(&text).map_err(|e| e.to_string())
    }

    fn upload(&self, file: &Path) {
        let data = std::fs::read(file).unwrap();
        ureq::post(&format!("{}/instances", self.base()))
            .header("Authorization", Self::auth())
            .header("Content-Type", "application/dicom")
            .send(&data[..])
            .unwrap_or_else(|e| panic!("upload {}: {e}", file.display()));
    }

    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().ok();
            c.wait().ok();
        }
    }
}

impl Drop for Orthanc {
    fn drop(&mut self) {
        self.stop();
    }
}

fn portplan_env(args: &[&str], user: &str, password: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_portplan"))
        .args(args)
        .env_remove("CI")
        .env_remove("PORTPLAN_DICOMWEB_TOKEN")
        .env("PORTPLAN_DICOMWEB_USER", user)
        .env("PORTPLAN_DICOMWEB_PASSWORD", password)
        .output()
        .expect("run portplan")
}

fn text(o: &Output) -> String {
    common::text(o)
}

fn str_tag(item: &serde_json::Value, tag: &str) -> String {
    item[tag]["Value"][0].as_str().unwrap_or_default().to_string()
}

/// No folder (or leftover temporary folder) named after `dest` in its parent.
fn nothing_written(dest: &Path) {
    assert!(!dest.exists(), "{} was written", dest.display());
    let name = dest.file_name().unwrap().to_string_lossy().to_string();
    let left: Vec<String> = std::fs::read_dir(dest.parent().unwrap())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.contains(&name))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn round_trip_through_orthanc_and_failures_leave_nothing_half_written() {
    let Some(src) = common::shared_ct("chest-midrc-419639-000082") else { return };
    let Some((bin, plugin)) = orthanc_binary() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let mut pacs = Orthanc::start(&bin, &plugin, &tmp.path().join("orthanc"));
    let mut files: Vec<PathBuf> = std::fs::read_dir(&src).unwrap().flatten().map(|e| e.path()).collect();
    files.sort();
    for f in &files {
        pacs.upload(f);
    }
    let ct = dicom_object::OpenFileOptions::new()
        .read_until(dicom_dictionary_std::tags::PIXEL_DATA)
        .open_file(&files[0])
        .unwrap();
    let study = ct.element(dicom_dictionary_std::tags::STUDY_INSTANCE_UID).unwrap().to_str().unwrap();
    let study = study.trim_end_matches('\0').to_string();
    let web = pacs.dicomweb();

    // pull: every instance, in one folder per series, with the completion marker.
    let pulled = tmp.path().join("pulled");
    let o = portplan_env(&["pull", &web, "--study", &study, "--out", pulled.to_str().unwrap()], USER, PASSWORD);
    assert!(o.status.success(), "{}", text(&o));
    let n = std::fs::read_dir(&pulled)
        .unwrap()
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "dcm"))
        .count();
    assert_eq!(n, files.len(), "{}", text(&o));
    assert!(pulled.join("portplan-pull.json").exists());
    assert!(!text(&o).contains(PASSWORD));

    // Wrong credentials: a clear error, non-zero exit, nothing written, the password never printed.
    let bad = tmp.path().join("bad-credentials");
    let o = portplan_env(&["pull", &web, "--study", &study, "--out", bad.to_str().unwrap()], USER, "wrong-pw-987");
    assert!(!o.status.success());
    assert!(text(&o).contains("refused the credentials"), "{}", text(&o));
    assert!(!text(&o).contains("wrong-pw-987"), "{}", text(&o));
    nothing_written(&bad);

    // Unknown study.
    let unknown = tmp.path().join("unknown");
    let o = portplan_env(
        &["pull", &web, "--study", "1.2.3.4.5.6.7.8.9", "--out", unknown.to_str().unwrap()],
        USER,
        PASSWORD,
    );
    assert!(!o.status.success());
    assert!(text(&o).contains("not found on the server"), "{}", text(&o));
    nothing_written(&unknown);

    // run on the study URL (pulls into OUT/source), then push OUT/dicom.
    let out = tmp.path().join("out");
    let url = format!("{web}/studies/{study}");
    let procedure = concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/cabg.toml");
    let o = portplan_env(&["run", &url, "--out", out.to_str().unwrap(), "--procedure", procedure], USER, PASSWORD);
    assert!(o.status.success(), "{}", text(&o));
    assert!(out.join("dicom/seg.dcm").exists() && out.join("dicom/report.dcm").exists());
    let o = portplan_env(&["push", &web, out.to_str().unwrap()], USER, PASSWORD);
    assert!(o.status.success(), "{}", text(&o));

    // The study now holds the CT, the PDF, the SEG and the SC series, all in the CT's study.
    let series = pacs.rest_get(&format!("/dicom-web/studies/{study}/series")).unwrap();
    let series = series.as_array().unwrap();
    let mut modalities: Vec<String> = series.iter().map(|s| str_tag(s, "00080060")).collect();
    modalities.sort();
    assert_eq!(modalities, ["CT", "DOC", "OT", "SEG"], "{series:?}");
    for s in series {
        assert_eq!(str_tag(s, "0020000D"), study);
    }
    let sc = std::fs::read_dir(out.join("dicom/sc")).unwrap().count();
    let instances = pacs.rest_get(&format!("/dicom-web/studies/{study}/instances")).unwrap();
    assert_eq!(instances.as_array().unwrap().len(), files.len() + 2 + sc);
    eprintln!("round trip: study {study} holds {modalities:?}, {} instances", files.len() + 2 + sc);

    // The server stopped in the middle of a transfer: an error naming the break, no folder.
    let cut = tmp.path().join("cut");
    let child = Command::new(env!("CARGO_BIN_EXE_portplan"))
        .args(["pull", &web, "--study", &study, "--out", cut.to_str().unwrap()])
        .env_remove("CI")
        .env("PORTPLAN_DICOMWEB_USER", USER)
        .env("PORTPLAN_DICOMWEB_PASSWORD", PASSWORD)
        .env("PORTPLAN_DICOMWEB_TEST_PAUSE_MS", "20")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t = Instant::now();
    let partial = |p: &Path| -> usize {
        std::fs::read_dir(p)
            .map(|d| {
                d.flatten()
                    .filter(|e| e.file_name().to_string_lossy().contains(".cut.pull-tmp-"))
                    .flat_map(|e| std::fs::read_dir(e.path()).unwrap().flatten().collect::<Vec<_>>())
                    .filter(|e| e.path().is_dir())
                    .map(|e| std::fs::read_dir(e.path()).map(|d| d.count()).unwrap_or(0))
                    .sum()
            })
            .unwrap_or(0)
    };
    while partial(tmp.path()) < 10 {
        assert!(t.elapsed() < Duration::from_secs(60), "the pull never started writing");
        std::thread::sleep(Duration::from_millis(10));
    }
    pacs.stop();
    let o = child.wait_with_output().unwrap();
    assert!(!o.status.success(), "a pull cut off halfway must fail: {}", text(&o));
    let t = text(&o);
    assert!(t.contains("transfer broke off") || t.contains("connection"), "{t}");
    nothing_written(&cut);
    eprintln!("interrupted pull: {}", t.lines().last().unwrap_or(""));
}

//! A DICOMweb client: QIDO-RS to find a study's series, WADO-RS to retrieve them, STOW-RS to store results.
//!
//! - Authentication from the environment, never printed: `PORTPLAN_DICOMWEB_TOKEN` (bearer), else
//!   `PORTPLAN_DICOMWEB_USER` and `PORTPLAN_DICOMWEB_PASSWORD` (basic). URLs are shown without any user info.
//! - TLS through rustls (ring), Mozilla's roots (webpki-roots).
//! - Timeouts: connect 10 s, response headers 60 s, each read 120 s. Connection failures, timeouts and 429/5xx
//!   answers are retried (3 attempts, 1 s then 2 s apart), saying so; other 4xx are not.
//! - A series is retrieved in one WADO-RS request and streamed to disk part by part (the multipart body is parsed as
//!   it arrives, never held whole in memory).
//! - [`pull`] writes into a temporary folder beside the destination and renames it into place only when every
//!   series is complete (instance counts checked against QIDO-RS), so an interrupted pull leaves no folder that
//!   ingest would take for complete; a failed pull removes its temporary folder.

use std::fs;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use serde_json::Value;

/// Environment variable holding a bearer token.
pub const ENV_TOKEN: &str = "PORTPLAN_DICOMWEB_TOKEN";
/// Environment variables holding basic-auth credentials.
pub const ENV_USER: &str = "PORTPLAN_DICOMWEB_USER";
pub const ENV_PASSWORD: &str = "PORTPLAN_DICOMWEB_PASSWORD";

/// Attempts per request (the first and two retries).
pub const ATTEMPTS: u32 = 3;

/// The marker a complete pull leaves in its folder.
pub const PULL_MARKER: &str = "portplan-pull.json";

/// Errors of the DICOMweb client. Messages name the URL (without credentials) and what to do.
#[derive(Debug, thiserror::Error)]
pub enum DicomWebError {
    #[error(
        "{url}: the server refused the credentials (HTTP {status}); set {ENV_TOKEN}, or {ENV_USER} and {ENV_PASSWORD}"
    )]
    Unauthorised { url: String, status: u16 },
    #[error("{url}: study {study} not found on the server")]
    StudyNotFound { url: String, study: String },
    #[error("{url}: study {study} holds no CT series (series found: {found})")]
    NoCtSeries { url: String, study: String, found: String },
    #[error("{url}: HTTP {status}: {body}")]
    Http { url: String, status: u16, body: String },
    #[error("{url}: {message} (after {attempts} attempt(s))")]
    Transport { url: String, message: String, attempts: u32 },
    #[error("{url}: the transfer broke off: {message}")]
    Incomplete { url: String, message: String },
    #[error("{url}: unexpected answer: {message}")]
    Protocol { url: String, message: String },
    #[error("{path}: {message}")]
    Local { path: PathBuf, message: String },
    #[error("not a DICOMweb study URL: {0} (expected BASE/studies/STUDY_UID)")]
    BadStudyUrl(String),
    #[error("{url}: the server did not store {failed} of {sent} instance(s): {detail}")]
    StoreFailed { url: String, sent: usize, failed: usize, detail: String },
}

/// Credentials, kept out of Debug output.
#[derive(Clone)]
enum Auth {
    None,
    Bearer(String),
    Basic(String),
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Auth::None => "none",
            Auth::Bearer(_) => "bearer (from the environment)",
            Auth::Basic(_) => "basic (from the environment)",
        })
    }
}

impl Auth {
    fn from_env() -> Auth {
        use base64::Engine;
        if let Ok(t) = std::env::var(ENV_TOKEN) {
            if !t.is_empty() {
                return Auth::Bearer(format!("Bearer {t}"));
            }
        }
        if let Ok(u) = std::env::var(ENV_USER) {
            let p = std::env::var(ENV_PASSWORD).unwrap_or_default();
            return Auth::Basic(format!(
                "Basic {}",
                base64::engine::general_purpose::STANDARD.encode(format!("{u}:{p}"))
            ));
        }
        Auth::None
    }

    fn header(&self) -> Option<&str> {
        match self {
            Auth::None => None,
            Auth::Bearer(h) | Auth::Basic(h) => Some(h),
        }
    }
}

/// `url` without any `user:password@`.
pub fn redact(url: &str) -> String {
    if let Some(scheme_end) = url.find("://") {
        let rest = &url[scheme_end + 3..];
        let host_end = rest.find('/').unwrap_or(rest.len());
        if let Some(at) = rest[..host_end].rfind('@') {
            return format!("{}://{}", &url[..scheme_end], &rest[at + 1..]);
        }
    }
    url.to_string()
}

/// Split `BASE/studies/UID[/...]` into (BASE, UID).
pub fn parse_study_url(url: &str) -> Result<(String, String), DicomWebError> {
    let bad = || DicomWebError::BadStudyUrl(redact(url));
    let i = url.rfind("/studies/").ok_or_else(bad)?;
    let base = url[..i].to_string();
    let uid = url[i + "/studies/".len()..].split('/').next().unwrap_or("").to_string();
    if base.is_empty() || uid.is_empty() || !uid.chars().all(|c| c.is_ascii_digit() || c == '.') {
        return Err(bad());
    }
    Ok((base, uid))
}

/// True when `s` names a DICOMweb URL rather than a folder.
pub fn is_url(s: &str) -> bool {
    s.starts_with("http://") || s.starts_with("https://")
}

/// A DICOMweb server.
#[derive(Debug)]
pub struct Client {
    base: String,
    agent: ureq::Agent,
    auth: Auth,
    /// Report retries and progress on stderr.
    pub verbose: bool,
    /// Pause before the n-th retry is `retry_pause * n`.
    pub retry_pause: Duration,
}

enum Outcome<T> {
    Done(T),
    Retry(String),
}

impl Client {
    /// A client for the server at `base` (e.g. `http://host:8042/dicom-web`), credentials from the environment.
    // ring's provider is deprecated in rustls 0.23.48 for lacking post-quantum key exchange; aws-lc-rs has it but
    // is a large C/cmake build. Classical TLS 1.2/1.3 is what hospital DICOMweb servers offer today.
    #[allow(deprecated)]
    pub fn new(base: &str) -> Client {
        let tls = ureq::tls::TlsConfig::builder()
            .provider(ureq::tls::TlsProvider::Rustls)
            .root_certs(ureq::tls::RootCerts::WebPki)
            .unversioned_rustls_crypto_provider(Arc::new(rustls::crypto::ring::default_provider()))
            .build();
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .tls_config(tls)
            .http_status_as_error(false)
            .timeout_connect(Some(Duration::from_secs(10)))
            .timeout_recv_response(Some(Duration::from_secs(60)))
            .timeout_per_read(Some(Duration::from_secs(120)))
            .user_agent(format!("portplan/{}", env!("CARGO_PKG_VERSION")))
            .build()
            .into();
        Client {
            base: base.trim_end_matches('/').to_string(),
            agent,
            auth: Auth::from_env(),
            verbose: true,
            retry_pause: Duration::from_secs(1),
        }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn say(&self, msg: &str) {
        if self.verbose {
            eprintln!("{msg}");
        }
    }

    /// Run `f` up to [`ATTEMPTS`] times while it asks for a retry.
    fn with_retries<T>(
        &self,
        url: &str,
        mut f: impl FnMut() -> Result<Outcome<T>, DicomWebError>,
    ) -> Result<T, DicomWebError> {
        let mut last = String::new();
        for attempt in 1..=ATTEMPTS {
            match f()? {
                Outcome::Done(v) => return Ok(v),
                Outcome::Retry(why) => {
                    last = why;
                    if attempt < ATTEMPTS {
                        self.say(&format!("{}: {last}; retrying ({} of {ATTEMPTS})", redact(url), attempt + 1));
                        std::thread::sleep(self.retry_pause * attempt);
                    }
                }
            }
        }
        Err(DicomWebError::Transport { url: redact(url), message: last, attempts: ATTEMPTS })
    }

    /// GET with `accept`; 2xx answers are handed back, 401/403 are credential errors, 429/5xx and transport
    /// failures are retried.
    fn get(&self, url: &str, accept: &str) -> Result<Result<ureq::http::Response<ureq::Body>, u16>, DicomWebError> {
        self.with_retries(url, || {
            let mut req = self.agent.get(url).header("Accept", accept);
            if let Some(h) = self.auth.header() {
                req = req.header("Authorization", h);
            }
            match req.call() {
                Err(e) => Ok(Outcome::Retry(transport_message(&e))),
                Ok(resp) => classify(url, resp),
            }
        })
    }

    /// QIDO-RS: a JSON array (an empty one for 204 No Content).
    fn qido(&self, path: &str) -> Result<Result<Vec<Value>, u16>, DicomWebError> {
        let url = self.url(path);
        match self.get(&url, "application/dicom+json")? {
            Err(status) => Ok(Err(status)),
            Ok(mut resp) => {
                if resp.status().as_u16() == 204 {
                    return Ok(Ok(vec![]));
                }
                let body = resp
                    .body_mut()
                    .with_config()
                    .limit(256 << 20)
                    .read_to_vec()
                    .map_err(|e| DicomWebError::Incomplete { url: redact(&url), message: e.to_string() })?;
                if body.iter().all(|b| b.is_ascii_whitespace()) {
                    return Ok(Ok(vec![]));
                }
                match serde_json::from_slice::<Value>(&body) {
                    Ok(Value::Array(a)) => Ok(Ok(a)),
                    Ok(_) | Err(_) => Err(DicomWebError::Protocol {
                        url: redact(&url),
                        message: "the QIDO-RS answer is not a JSON array".into(),
                    }),
                }
            }
        }
    }

    /// The series of `study` (QIDO-RS), each as (SeriesInstanceUID, Modality, number of instances if given).
    pub fn series(&self, study: &str) -> Result<Vec<(String, String, Option<u64>)>, DicomWebError> {
        let path = format!("/studies/{study}/series");
        let not_found = || DicomWebError::StudyNotFound { url: redact(&self.url(&path)), study: study.into() };
        let items = match self.qido(&path)? {
            Ok(v) => v,
            Err(404) => return Err(not_found()),
            Err(status) => {
                return Err(DicomWebError::Http { url: redact(&self.url(&path)), status, body: String::new() })
            }
        };
        if items.is_empty() {
            return Err(not_found());
        }
        Ok(items
            .iter()
            .filter_map(|it| {
                let uid = json_str(it, "0020000E")?;
                let modality = json_str(it, "00080060").unwrap_or_default();
                let n = it["00201209"]["Value"][0]
                    .as_u64()
                    .or_else(|| it["00201209"]["Value"][0].as_str().and_then(|s| s.trim().parse().ok()));
                Some((uid, modality, n))
            })
            .collect())
    }

    /// WADO-RS: retrieve one series into `dir` (one file per instance, `<SOPInstanceUID>.dcm`), streamed.
    /// Returns the number of instances written. A retried series starts again from an empty folder.
    pub fn retrieve_series(&self, study: &str, series: &str, dir: &Path) -> Result<usize, DicomWebError> {
        let url = self.url(&format!("/studies/{study}/series/{series}"));
        self.with_retries(&url, || {
            if dir.exists() {
                fs::remove_dir_all(dir).map_err(|e| local(dir, e))?;
            }
            fs::create_dir_all(dir).map_err(|e| local(dir, e))?;
            let mut req = self.agent.get(&url).header("Accept", "multipart/related; type=\"application/dicom\"");
            if let Some(h) = self.auth.header() {
                req = req.header("Authorization", h);
            }
            let resp = match req.call() {
                Err(e) => return Ok(Outcome::Retry(transport_message(&e))),
                Ok(r) => r,
            };
            let resp = match classify(&url, resp)? {
                Outcome::Retry(w) => return Ok(Outcome::Retry(w)),
                Outcome::Done(Err(status)) => {
                    return Err(DicomWebError::Http { url: redact(&url), status, body: String::new() })
                }
                Outcome::Done(Ok(r)) => r,
            };
            let ctype = resp.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
            let boundary = boundary_of(&ctype).ok_or_else(|| DicomWebError::Protocol {
                url: redact(&url),
                message: format!("not a multipart answer (Content-Type {ctype:?})"),
            })?;
            let reader = resp.into_body().into_reader();
            let mut n = 0usize;
            // For the tests' interrupted transfer only: a pause after each instance written.
            let pause: Option<u64> = std::env::var("PORTPLAN_DICOMWEB_TEST_PAUSE_MS").ok().and_then(|v| v.parse().ok());
            let result = read_multipart(reader, &boundary, |part: &mut dyn Read| {
                let tmp = dir.join(format!(".part-{n}.tmp"));
                let f = fs::File::create(&tmp).map_err(|e| PartError::Local(local(&tmp, e)))?;
                let mut w = std::io::BufWriter::with_capacity(1 << 20, f);
                std::io::copy(part, &mut w).map_err(PartError::Read)?;
                let f = w.into_inner().map_err(|e| PartError::Local(local(&tmp, e.into_error())))?;
                f.sync_all().ok();
                drop(f);
                let sop = sop_instance_uid(&tmp).unwrap_or_else(|| format!("instance-{n:05}"));
                let path = dir.join(format!("{sop}.dcm"));
                fs::rename(&tmp, &path).map_err(|e| PartError::Local(local(&path, e)))?;
                n += 1;
                if let Some(ms) = pause {
                    std::thread::sleep(Duration::from_millis(ms));
                }
                Ok(())
            });
            match result {
                Ok(()) => Ok(Outcome::Done(n)),
                Err(PartError::Local(e)) => Err(e),
                // A broken connection is retried: the whole series again.
                Err(PartError::Read(e)) => {
                    Ok(Outcome::Retry(format!("the transfer broke off after {n} instance(s) ({e})")))
                }
                Err(PartError::Format(m)) => {
                    Err(DicomWebError::Incomplete { url: redact(&url), message: format!("after {n} instance(s): {m}") })
                }
            }
        })
    }

    /// STOW-RS: store the files (one request each, so that memory stays bounded by the largest file).
    pub fn store(&self, files: &[PathBuf]) -> Result<usize, DicomWebError> {
        let url = self.url("/studies");
        let boundary = "portplan-stow-6f1c2a9d4e8b";
        let mut stored = 0;
        for path in files {
            let data = fs::read(path).map_err(|e| local(path, e))?;
            let mut body = Vec::with_capacity(data.len() + 256);
            write!(body, "--{boundary}\r\nContent-Type: application/dicom\r\n\r\n").expect("in memory");
            body.extend_from_slice(&data);
            write!(body, "\r\n--{boundary}--\r\n").expect("in memory");
            drop(data);
            let answer = self.with_retries(&url, || {
                let mut req = self.agent.post(&url).header("Accept", "application/dicom+json").header(
                    "Content-Type",
                    format!("multipart/related; type=\"application/dicom\"; boundary={boundary}"),
                );
                if let Some(h) = self.auth.header() {
                    req = req.header("Authorization", h);
                }
                match req.send(&body[..]) {
                    Err(e) => Ok(Outcome::Retry(transport_message(&e))),
                    Ok(resp) => classify(&url, resp),
                }
            })?;
            let mut resp = match answer {
                Ok(r) => r,
                Err(status) => {
                    return Err(DicomWebError::Http { url: redact(&url), status, body: path.display().to_string() })
                }
            };
            let text = resp.body_mut().read_to_string().unwrap_or_default();
            if let Ok(v) = serde_json::from_str::<Value>(&text) {
                let failed = v["00081198"]["Value"].as_array().map(|a| a.len()).unwrap_or(0);
                if failed > 0 {
                    let reason = v["00081198"]["Value"][0]["00081197"]["Value"][0].clone();
                    return Err(DicomWebError::StoreFailed {
                        url: redact(&url),
                        sent: 1,
                        failed,
                        detail: format!("{} (failure reason {reason})", path.display()),
                    });
                }
            }
            stored += 1;
            self.say(&format!("push: stored {}", path.display()));
        }
        Ok(stored)
    }
}

fn json_str(item: &Value, tag: &str) -> Option<String> {
    item[tag]["Value"][0].as_str().map(|s| s.to_string())
}

fn local(path: &Path, e: std::io::Error) -> DicomWebError {
    DicomWebError::Local { path: path.to_path_buf(), message: e.to_string() }
}

fn transport_message(e: &ureq::Error) -> String {
    match e {
        ureq::Error::Timeout(t) => format!("timed out ({t})"),
        ureq::Error::Io(io) => format!("connection failed: {io}"),
        other => other.to_string(),
    }
}

/// Sort an answer: Ok(Ok(resp)) for 2xx, Ok(Err(status)) for 404 and other 4xx the caller handles, retry for
/// 408/429/5xx, an error for 401/403.
fn classify(
    url: &str,
    mut resp: ureq::http::Response<ureq::Body>,
) -> Result<Outcome<Result<ureq::http::Response<ureq::Body>, u16>>, DicomWebError> {
    let status = resp.status().as_u16();
    match status {
        200..=299 => Ok(Outcome::Done(Ok(resp))),
        401 | 403 => Err(DicomWebError::Unauthorised { url: redact(url), status }),
        408 | 429 | 500..=599 => Ok(Outcome::Retry(format!("HTTP {status}"))),
        404 => Ok(Outcome::Done(Err(404))),
        _ => {
            let body = resp.body_mut().with_config().limit(4096).read_to_string().unwrap_or_default();
            let body: String = body.chars().take(300).collect();
            Err(DicomWebError::Http { url: redact(url), status, body })
        }
    }
}

/// The boundary parameter of a multipart Content-Type.
pub fn boundary_of(content_type: &str) -> Option<String> {
    if !content_type.to_ascii_lowercase().starts_with("multipart/") {
        return None;
    }
    for p in content_type.split(';').skip(1) {
        let p = p.trim();
        if let Some((k, v)) = p.split_once('=') {
            if k.trim().eq_ignore_ascii_case("boundary") {
                return Some(v.trim().trim_matches('"').to_string());
            }
        }
    }
    None
}

/// Why reading a multipart body stopped.
#[derive(Debug)]
pub enum PartError {
    Read(std::io::Error),
    Format(String),
    Local(DicomWebError),
}

/// A part's body, read up to the next delimiter. `pending[start..]` holds bytes read from `inner` but not yet handed
/// out, of which the first `clean` are known to hold no delimiter (so each byte is searched about once).
struct PartReader<'a, R: BufRead> {
    inner: &'a mut R,
    delimiter: Vec<u8>,
    pending: Vec<u8>,
    start: usize,
    clean: usize,
    done: bool,
}

impl<R: BufRead> PartReader<'_, R> {
    /// What is left unread (the delimiter and beyond, once done).
    fn rest(mut self) -> Vec<u8> {
        self.pending.split_off(self.start)
    }
}

impl<R: BufRead> Read for PartReader<'_, R> {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        loop {
            if self.clean > 0 {
                let n = self.clean.min(out.len());
                out[..n].copy_from_slice(&self.pending[self.start..self.start + n]);
                self.start += n;
                self.clean -= n;
                return Ok(n);
            }
            if self.done {
                return Ok(0);
            }
            let avail = &self.pending[self.start..];
            if let Some(pos) = find(avail, &self.delimiter) {
                if pos == 0 {
                    self.done = true;
                    return Ok(0);
                }
                self.clean = pos;
                continue;
            }
            let safe = avail.len().saturating_sub(self.delimiter.len() - 1);
            if safe > 0 {
                self.clean = safe;
                continue;
            }
            if self.start > 0 {
                self.pending.drain(..self.start);
                self.start = 0;
            }
            let buf = self.inner.fill_buf()?;
            if buf.is_empty() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "the connection closed in the middle of an instance",
                ));
            }
            let n = buf.len();
            self.pending.extend_from_slice(buf);
            self.inner.consume(n);
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Read a multipart body, handing each part's content to `on_part` as a stream. Fails on a body that ends before
/// the closing delimiter.
pub fn read_multipart(
    reader: impl Read,
    boundary: &str,
    mut on_part: impl FnMut(&mut dyn Read) -> Result<(), PartError>,
) -> Result<(), PartError> {
    let mut r = BufReader::with_capacity(1 << 20, reader);
    let open = format!("--{boundary}");
    // Preamble up to the first delimiter line.
    let mut line = Vec::new();
    loop {
        line.clear();
        let n = r.read_until(b'\n', &mut line).map_err(PartError::Read)?;
        if n == 0 {
            return Err(PartError::Format("the answer ended before its first part".into()));
        }
        let l = trim_crlf(&line);
        if l == open.as_bytes() {
            break;
        }
        if l == format!("{open}--").as_bytes() {
            return Ok(());
        }
    }
    let delimiter = format!("\r\n--{boundary}").into_bytes();
    let mut pending = Vec::new();
    loop {
        // Headers of this part (from `pending` first, then the reader).
        let mut headers_done = false;
        let mut header_bytes = std::mem::take(&mut pending);
        while !headers_done {
            if let Some(p) = find(&header_bytes, b"\r\n\r\n") {
                pending = header_bytes.split_off(p + 4);
                headers_done = true;
            } else if header_bytes.starts_with(b"\r\n") {
                pending = header_bytes.split_off(2);
                headers_done = true;
            } else {
                let buf = r.fill_buf().map_err(PartError::Read)?;
                if buf.is_empty() {
                    return Err(PartError::Read(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        "the connection closed in a part's headers",
                    )));
                }
                let n = buf.len();
                header_bytes.extend_from_slice(buf);
                r.consume(n);
            }
        }
        let mut part =
            PartReader { inner: &mut r, delimiter: delimiter.clone(), pending, start: 0, clean: 0, done: false };
        on_part(&mut part)?;
        // Drain whatever the consumer left of this part.
        std::io::copy(&mut part, &mut std::io::sink()).map_err(PartError::Read)?;
        let mut rest = part.rest();
        // `rest` starts with the delimiter; then "--" (the end) or CRLF (another part).
        while rest.len() < delimiter.len() + 2 {
            let buf = r.fill_buf().map_err(PartError::Read)?;
            if buf.is_empty() {
                return Err(PartError::Read(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    "the connection closed at a part boundary",
                )));
            }
            let n = buf.len();
            rest.extend_from_slice(buf);
            r.consume(n);
        }
        let after = &rest[delimiter.len()..];
        if after.starts_with(b"--") {
            return Ok(());
        }
        // Skip transport padding up to the line end.
        let Some(eol) = find(after, b"\r\n") else {
            return Err(PartError::Format("malformed delimiter line".into()));
        };
        pending = after[eol + 2..].to_vec();
    }
}

fn trim_crlf(l: &[u8]) -> &[u8] {
    let mut l = l;
    while let Some((&last, rest)) = l.split_last() {
        if last == b'\n' || last == b'\r' {
            l = rest;
        } else {
            break;
        }
    }
    l
}

/// The SOPInstanceUID of a Part-10 file, if it reads as one.
fn sop_instance_uid(path: &Path) -> Option<String> {
    let obj =
        dicom_object::OpenFileOptions::new().read_until(dicom_dictionary_std::tags::PIXEL_DATA).open_file(path).ok()?;
    let uid = obj.meta().media_storage_sop_instance_uid().trim_end_matches(['\0', ' ']).to_string();
    (!uid.is_empty() && uid.chars().all(|c| c.is_ascii_digit() || c == '.')).then_some(uid)
}

/// Removes a folder on drop unless disarmed.
struct TempDir(Option<PathBuf>);

impl Drop for TempDir {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            fs::remove_dir_all(p).ok();
        }
    }
}

/// What a pull fetched.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PullRecord {
    pub base: String,
    pub study: String,
    /// (SeriesInstanceUID, modality, instances).
    pub series: Vec<(String, String, usize)>,
}

/// Pull the CT series of `study` from `base` into `out` (`<SOPInstanceUID>.dcm`, all series in one folder), atomically: into
/// `.<name>.pull-tmp-<pid>` beside `out`, renamed into place when complete. An `out` that holds a previous complete
/// pull (its marker) is replaced; any other existing, non-empty `out` is refused.
pub fn pull(client: &Client, study: &str, out: &Path) -> Result<PullRecord, DicomWebError> {
    if out.exists() {
        let empty = fs::read_dir(out).map(|mut d| d.next().is_none()).unwrap_or(false);
        if !empty && !out.join(PULL_MARKER).exists() {
            return Err(DicomWebError::Local {
                path: out.to_path_buf(),
                message: "exists and is not a folder an earlier pull made; choose another --out".into(),
            });
        }
    }
    let series = client.series(study)?;
    let ct: Vec<_> = series.iter().filter(|s| s.1 == "CT").cloned().collect();
    if ct.is_empty() {
        return Err(DicomWebError::NoCtSeries {
            url: redact(&client.url(&format!("/studies/{study}/series"))),
            study: study.into(),
            found: series.iter().map(|s| format!("{} {}", s.1, s.0)).collect::<Vec<_>>().join(", "),
        });
    }
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&parent).map_err(|e| local(&parent, e))?;
    let name = out.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "pull".into());
    let tmp = parent.join(format!(".{name}.pull-tmp-{}", std::process::id()));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(|e| local(&tmp, e))?;
    }
    fs::create_dir(&tmp).map_err(|e| local(&tmp, e))?;
    let mut guard = TempDir(Some(tmp.clone()));
    let mut record = PullRecord { base: redact(&client.base), study: study.into(), series: vec![] };
    for (uid, modality, expected) in &ct {
        let dir = tmp.join(uid);
        let n = client.retrieve_series(study, uid, &dir)?;
        if let Some(e) = expected {
            if n as u64 != *e {
                return Err(DicomWebError::Incomplete {
                    url: redact(&client.url(&format!("/studies/{study}/series/{uid}"))),
                    message: format!("{n} instance(s) received, the server lists {e}"),
                });
            }
        }
        client.say(&format!("pull: series {uid} ({modality}): {n} instance(s)"));
        record.series.push((uid.clone(), modality.clone(), n));
    }
    // Flatten: every instance directly in the folder (one study, whatever its series), so that `run` takes it as
    // one study rather than a batch of series.
    for (uid, _, _) in &record.series {
        let dir = tmp.join(uid);
        for e in fs::read_dir(&dir).map_err(|e| local(&dir, e))? {
            let p = e.map_err(|e| local(&dir, e))?.path();
            let dest = tmp.join(p.file_name().expect("a file"));
            fs::rename(&p, &dest).map_err(|e| local(&dest, e))?;
        }
        fs::remove_dir(&dir).map_err(|e| local(&dir, e))?;
    }
    let marker = tmp.join(PULL_MARKER);
    fs::write(&marker, serde_json::to_vec_pretty(&record).expect("serialisable")).map_err(|e| local(&marker, e))?;
    if out.exists() {
        let old = parent.join(format!(".{name}.pull-old-{}", std::process::id()));
        fs::rename(out, &old).map_err(|e| local(out, e))?;
        fs::rename(&tmp, out).map_err(|e| local(out, e))?;
        fs::remove_dir_all(&old).ok();
    } else {
        fs::rename(&tmp, out).map_err(|e| local(out, e))?;
    }
    guard.0 = None;
    Ok(record)
}

/// The DICOM files `push` sends from `out`: `OUT/dicom/` (report.dcm, seg.dcm, sc/*.dcm) when it exists, else
/// every `.dcm` under `out`; sorted.
pub fn files_to_push(out: &Path) -> Result<Vec<PathBuf>, DicomWebError> {
    let root = if out.join("dicom").is_dir() { out.join("dicom") } else { out.to_path_buf() };
    let mut files = Vec::new();
    let mut stack = vec![root.clone()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(&d).map_err(|e| local(&d, e))? {
            let p = e.map_err(|e| local(&d, e))?.path();
            if p.is_dir() {
                if !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.')) {
                    stack.push(p);
                }
            } else if p.extension().is_some_and(|x| x == "dcm") {
                files.push(p);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DicomWebError::Local {
            path: root,
            message: "no .dcm file to push (run `portplan run` first: it writes OUT/dicom/)".into(),
        });
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multipart_parts_stream_out_and_truncation_is_an_error() {
        let body = b"preamble\r\n--b0\r\nContent-Type: application/dicom\r\n\r\nfirst\r\n--b\r\n--b0\r\nContent-Type: application/dicom\r\n\r\nsecond part\r\n--b0--\r\n";
        let mut parts = Vec::new();
        read_multipart(&body[..], "b0", |r| {
            let mut v = Vec::new();
            r.read_to_end(&mut v).map_err(PartError::Read)?;
            parts.push(v);
            Ok(())
        })
        .unwrap();
        assert_eq!(parts, vec![b"first\r\n--b".to_vec(), b"second part".to_vec()]);
        let cut = &body[..body.len() - 20];
        let r = read_multipart(cut, "b0", |r| {
            let mut v = Vec::new();
            r.read_to_end(&mut v).map_err(PartError::Read)?;
            Ok(())
        });
        assert!(r.is_err());
    }

    #[test]
    fn urls() {
        assert_eq!(redact("https://u:p@host:1/x"), "https://host:1/x");
        assert_eq!(
            parse_study_url("http://h:8042/dicom-web/studies/1.2.3").unwrap(),
            ("http://h:8042/dicom-web".to_string(), "1.2.3".to_string())
        );
        assert!(parse_study_url("http://h/x").is_err());
        assert_eq!(boundary_of("multipart/related; type=\"application/dicom\"; boundary=abc").unwrap(), "abc");
    }
}

//! One-time sign-in codes (the dashboard's `/#signin=<code>` links), as the database keeps
//! them: a code is 32 random bytes (64 hex digits) that only its holder knows; its row is
//! found by a hash of it and holds the token's secret sealed with a key derived from it
//! (ChaCha20-Poly1305), so the database alone (a backup, a replica) signs nobody in.

use aws_lc_rs::aead::{Aad, CHACHA20_POLY1305, LessSafeKey, Nonce, UnboundKey};
use sha2::{Digest, Sha256};

/// A new code.
pub(crate) fn new_code() -> String {
    let bytes: [u8; 32] = rand::random();
    hex::encode(bytes)
}

fn derive(purpose: &[u8], code: &str) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"flyscan sign-in code\0");
    h.update(purpose);
    h.update(b"\0");
    h.update(code.as_bytes());
    h.finalize().into()
}

/// The key of a code's row (hex).
pub(crate) fn lookup(code: &str) -> String {
    hex::encode(derive(b"lookup", code))
}

fn key(code: &str) -> LessSafeKey {
    // A 32-byte key is what ChaCha20-Poly1305 takes: this cannot fail.
    let key = UnboundKey::new(&CHACHA20_POLY1305, &derive(b"seal", code))
        .expect("a 32-byte ChaCha20-Poly1305 key");
    LessSafeKey::new(key)
}

/// Each key seals one message only (it is derived from a fresh random code), so a fixed
/// nonce never repeats under a key.
fn nonce() -> Nonce {
    Nonce::assume_unique_for_key([0; 12])
}

/// `secret` sealed under `code` (hex).
pub(crate) fn seal(code: &str, secret: &str) -> crate::Result<String> {
    let mut data = secret.as_bytes().to_vec();
    key(code)
        .seal_in_place_append_tag(nonce(), Aad::empty(), &mut data)
        .map_err(|_| crate::StoreError::Invalid("could not seal a sign-in code".into()))?;
    Ok(hex::encode(data))
}

/// The secret sealed under `code`, or None when `sealed` was not sealed under it.
pub(crate) fn open(code: &str, sealed: &str) -> Option<String> {
    let mut data = hex::decode(sealed).ok()?;
    let plain = key(code)
        .open_in_place(nonce(), Aad::empty(), &mut data)
        .ok()?;
    String::from_utf8(plain.to_vec()).ok()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_secret_opens_with_its_code_only() {
        let code = new_code();
        assert_eq!(code.len(), 64);
        let sealed = seal(&code, "fls_secret").unwrap();
        assert!(!sealed.contains(&hex::encode("fls_secret")));
        assert_eq!(open(&code, &sealed).as_deref(), Some("fls_secret"));
        assert_eq!(open(&new_code(), &sealed), None);
        let mut tampered = hex::decode(&sealed).unwrap();
        tampered[0] ^= 1;
        assert_eq!(open(&code, &hex::encode(tampered)), None);
        assert_ne!(lookup(&code), lookup(&new_code()));
        assert_ne!(lookup(&code), sealed);
    }
}

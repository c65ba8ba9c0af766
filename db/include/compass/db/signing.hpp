// Station keys and certificate signatures: Ed25519 (RFC 8032) through OpenSSL's EVP interface.
//
// Flow: `compass-rig keygen` makes a SigningKey and writes it as PEM (the private key PKCS#8,
// the public key SubjectPublicKeyInfo); the station loads its private key from
// `[station] signing_key` and signs each certificate's canonical payload
// (certificate_payload.hpp); `verify --trust` loads public keys and checks the signatures. A key
// is named by its fingerprint: the lower-case hex SHA-256 of its raw 32-byte public key, the
// same figure `openssl pkey -pubin -outform DER | tail -c 32 | sha256sum` gives
// (docs/certificates.md).
//
// Errors: a file that cannot be read, is not PEM or holds another kind of key throws KeyError
// with one line naming the file. Nothing here prompts for a passphrase (an encrypted key is
// refused).
//
// Thread safety: keys are immutable after construction; sign() and verify() may be called from
// several threads at once.
#pragma once

#include <cstddef>
#include <filesystem>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>

struct evp_pkey_st;  // OpenSSL's EVP_PKEY, kept out of this header

namespace compass::db {

/// A key that cannot be read, parsed or used; what() is one line naming the file.
class KeyError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

inline constexpr std::size_t kEd25519PublicKeyBytes = 32;
inline constexpr std::size_t kEd25519SeedBytes = 32;

/// Lower-case hex SHA-256 of a raw Ed25519 public key (32 bytes): how a certificate names the
/// key that signed it.
std::string key_fingerprint(std::string_view raw_public_key);

/// An Ed25519 public key: verifies signatures.
class PublicKey {
 public:
  /// From PEM text (SubjectPublicKeyInfo, "-----BEGIN PUBLIC KEY-----"); `source` names it in
  /// errors.
  static PublicKey from_pem(std::string_view pem, const std::string& source);
  /// Reads a PEM file (as `compass-rig keygen` writes NAME.pub).
  static PublicKey load(const std::filesystem::path& file);
  /// From the raw 32-byte key of RFC 8032.
  static PublicKey from_raw(std::string_view raw);

  const std::string& raw() const noexcept { return raw_; }  ///< 32 bytes
  const std::string& fingerprint() const noexcept { return fingerprint_; }
  std::string pem() const;  ///< SubjectPublicKeyInfo PEM
  /// True when `signature` is a valid Ed25519 signature of exactly `message` by this key (a
  /// signature of any length other than 64 bytes is not).
  bool verify(std::string_view message, std::string_view signature) const;

 private:
  explicit PublicKey(std::shared_ptr<evp_pkey_st> key);
  std::shared_ptr<evp_pkey_st> key_;
  std::string raw_;
  std::string fingerprint_;
};

/// An Ed25519 private key: signs.
class SigningKey {
 public:
  /// A new key from the operating system's random source.
  static SigningKey generate();
  /// From PEM text (PKCS#8, "-----BEGIN PRIVATE KEY-----"); `source` names it in errors.
  static SigningKey from_pem(std::string_view pem, const std::string& source);
  /// Reads a PEM file (as `compass-rig keygen` writes NAME.key).
  static SigningKey load(const std::filesystem::path& file);
  /// From the 32-byte private key (seed) of RFC 8032.
  static SigningKey from_seed(std::string_view seed);

  /// The 64-byte signature of `message`.
  std::string sign(std::string_view message) const;
  const PublicKey& public_key() const noexcept { return public_key_; }
  const std::string& fingerprint() const noexcept { return public_key_.fingerprint(); }
  std::string pem() const;  ///< PKCS#8 PEM, unencrypted

 private:
  SigningKey(std::shared_ptr<evp_pkey_st> key, PublicKey public_key);
  std::shared_ptr<evp_pkey_st> key_;
  PublicKey public_key_;
};

/// Standard base64 (RFC 4648, with padding, no line breaks).
std::string base64_encode(std::string_view bytes);
/// The bytes of standard base64 text (padding required, no whitespace); none if it is not.
std::optional<std::string> base64_decode(std::string_view text);

}  // namespace compass::db

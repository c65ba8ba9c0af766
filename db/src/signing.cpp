// Ed25519 keys, signatures and base64 through OpenSSL (signing.hpp).
#include "compass/db/signing.hpp"

#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/evp.h>
#include <openssl/pem.h>

#include <cerrno>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>

#include "compass/db/run_store.hpp"

namespace compass::db {

namespace fs = std::filesystem;

namespace {

/// Key files are small; anything larger is not one (and is not read whole).
constexpr std::uintmax_t kMaxKeyFileBytes = 64 * 1024;

/// OpenSSL's most recent error as text (and the queue cleared), for messages.
std::string openssl_reason() {
  const unsigned long code = ERR_peek_last_error();
  ERR_clear_error();
  if (code == 0) return "unknown OpenSSL error";
  char buf[256];
  ERR_error_string_n(code, buf, sizeof buf);
  return buf;
}

std::shared_ptr<EVP_PKEY> own(EVP_PKEY* key) { return {key, EVP_PKEY_free}; }

using Bio = std::unique_ptr<BIO, decltype(&BIO_free)>;
using MdCtx = std::unique_ptr<EVP_MD_CTX, decltype(&EVP_MD_CTX_free)>;

/// Never asks for a passphrase: an encrypted key fails to load instead of prompting.
int no_passphrase(char*, int, int, void*) { return -1; }

std::string read_key_file(const fs::path& file) {
  std::error_code ec;
  const auto status = fs::status(file, ec);
  if (ec || !fs::exists(status))
    throw KeyError(file.string() + ": cannot read the key file (" +
                   (ec ? ec.message() : std::string("No such file or directory")) + ")");
  if (fs::is_directory(status)) throw KeyError(file.string() + ": is a directory, not a key file");
  if (fs::is_regular_file(status) && fs::file_size(file, ec) > kMaxKeyFileBytes)
    throw KeyError(file.string() + ": too large for a key file (a PEM key is a few hundred bytes)");
  std::ifstream in(file, std::ios::binary);
  if (!in) throw KeyError(file.string() + ": cannot read the key file (" + std::strerror(errno) + ")");
  std::string text;
  char buf[4096];
  while (in.read(buf, sizeof buf) || in.gcount() > 0) {
    text.append(buf, static_cast<std::size_t>(in.gcount()));
    if (text.size() > kMaxKeyFileBytes) throw KeyError(file.string() + ": too large for a key file");
  }
  if (in.bad()) throw KeyError(file.string() + ": cannot read the key file (read error)");
  return text;
}

std::string raw_public_of(EVP_PKEY* key) {
  std::string raw(kEd25519PublicKeyBytes, '\0');
  std::size_t length = raw.size();
  if (EVP_PKEY_get_raw_public_key(key, reinterpret_cast<unsigned char*>(raw.data()), &length) != 1 ||
      length != kEd25519PublicKeyBytes)
    throw KeyError("cannot read the Ed25519 public key: " + openssl_reason());
  return raw;
}

Bio memory_bio(std::string_view text) {
  if (text.size() > static_cast<std::size_t>(std::numeric_limits<int>::max())) return {nullptr, BIO_free};
  return {BIO_new_mem_buf(text.data(), static_cast<int>(text.size())), BIO_free};
}

std::string bio_text(BIO* bio) {
  char* data = nullptr;
  const long n = BIO_get_mem_data(bio, &data);
  return n > 0 ? std::string(data, static_cast<std::size_t>(n)) : std::string();
}

}  // namespace

std::string key_fingerprint(std::string_view raw_public_key) { return RunStore::sha256_hex(raw_public_key); }

// ---- PublicKey ----

PublicKey::PublicKey(std::shared_ptr<evp_pkey_st> key)
    : key_(std::move(key)), raw_(raw_public_of(key_.get())), fingerprint_(key_fingerprint(raw_)) {}

PublicKey PublicKey::from_pem(std::string_view pem, const std::string& source) {
  ERR_clear_error();
  Bio bio = memory_bio(pem);
  if (!bio) throw KeyError(source + ": cannot read the public key: " + openssl_reason());
  EVP_PKEY* key = PEM_read_bio_PUBKEY(bio.get(), nullptr, no_passphrase, nullptr);
  if (key == nullptr) {
    ERR_clear_error();
    throw KeyError(source + ": not a PEM public key (expected \"-----BEGIN PUBLIC KEY-----\", as compass-rig keygen "
                            "writes NAME.pub)");
  }
  auto owned = own(key);
  if (EVP_PKEY_get_id(key) != EVP_PKEY_ED25519)
    throw KeyError(source + ": a " + std::string(EVP_PKEY_get0_type_name(key) ? EVP_PKEY_get0_type_name(key) : "non-Ed25519") +
                   " public key, not an Ed25519 one");
  return PublicKey(std::move(owned));
}

PublicKey PublicKey::load(const fs::path& file) { return from_pem(read_key_file(file), file.string()); }

PublicKey PublicKey::from_raw(std::string_view raw) {
  if (raw.size() != kEd25519PublicKeyBytes)
    throw KeyError("an Ed25519 public key is 32 bytes, not " + std::to_string(raw.size()));
  ERR_clear_error();
  EVP_PKEY* key = EVP_PKEY_new_raw_public_key(EVP_PKEY_ED25519, nullptr,
                                              reinterpret_cast<const unsigned char*>(raw.data()), raw.size());
  if (key == nullptr) throw KeyError("not an Ed25519 public key: " + openssl_reason());
  return PublicKey(own(key));
}

std::string PublicKey::pem() const {
  Bio bio(BIO_new(BIO_s_mem()), BIO_free);
  if (!bio || PEM_write_bio_PUBKEY(bio.get(), key_.get()) != 1)
    throw KeyError("cannot write the public key: " + openssl_reason());
  return bio_text(bio.get());
}

bool PublicKey::verify(std::string_view message, std::string_view signature) const {
  if (signature.size() != kEd25519SignatureBytes) return false;
  MdCtx ctx(EVP_MD_CTX_new(), EVP_MD_CTX_free);
  if (!ctx || EVP_DigestVerifyInit(ctx.get(), nullptr, nullptr, nullptr, key_.get()) != 1) {
    ERR_clear_error();
    return false;
  }
  const int rc = EVP_DigestVerify(ctx.get(), reinterpret_cast<const unsigned char*>(signature.data()), signature.size(),
                                  reinterpret_cast<const unsigned char*>(message.data()), message.size());
  ERR_clear_error();
  return rc == 1;
}

// ---- SigningKey ----

SigningKey::SigningKey(std::shared_ptr<evp_pkey_st> key, PublicKey public_key)
    : key_(std::move(key)), public_key_(std::move(public_key)) {}

namespace {

/// The public half of a private key, as a key of its own.
PublicKey public_half(EVP_PKEY* key) { return PublicKey::from_raw(raw_public_of(key)); }

}  // namespace

SigningKey SigningKey::generate() {
  ERR_clear_error();
  std::unique_ptr<EVP_PKEY_CTX, decltype(&EVP_PKEY_CTX_free)> ctx(EVP_PKEY_CTX_new_id(EVP_PKEY_ED25519, nullptr),
                                                                  EVP_PKEY_CTX_free);
  EVP_PKEY* key = nullptr;
  if (!ctx || EVP_PKEY_keygen_init(ctx.get()) != 1 || EVP_PKEY_keygen(ctx.get(), &key) != 1 || key == nullptr)
    throw KeyError("cannot generate an Ed25519 key: " + openssl_reason());
  auto owned = own(key);
  PublicKey pub = public_half(key);
  return SigningKey(std::move(owned), std::move(pub));
}

SigningKey SigningKey::from_pem(std::string_view pem, const std::string& source) {
  ERR_clear_error();
  Bio bio = memory_bio(pem);
  if (!bio) throw KeyError(source + ": cannot read the private key: " + openssl_reason());
  EVP_PKEY* key = PEM_read_bio_PrivateKey(bio.get(), nullptr, no_passphrase, nullptr);
  if (key == nullptr) {
    ERR_clear_error();
    throw KeyError(source + ": not an unencrypted PEM private key (expected \"-----BEGIN PRIVATE KEY-----\", as "
                            "compass-rig keygen writes NAME.key)");
  }
  auto owned = own(key);
  if (EVP_PKEY_get_id(key) != EVP_PKEY_ED25519)
    throw KeyError(source + ": a " + std::string(EVP_PKEY_get0_type_name(key) ? EVP_PKEY_get0_type_name(key) : "non-Ed25519") +
                   " private key, not an Ed25519 one");
  PublicKey pub = public_half(key);
  return SigningKey(std::move(owned), std::move(pub));
}

SigningKey SigningKey::load(const fs::path& file) { return from_pem(read_key_file(file), file.string()); }

SigningKey SigningKey::from_seed(std::string_view seed) {
  if (seed.size() != kEd25519SeedBytes)
    throw KeyError("an Ed25519 private key is 32 bytes, not " + std::to_string(seed.size()));
  ERR_clear_error();
  EVP_PKEY* key = EVP_PKEY_new_raw_private_key(EVP_PKEY_ED25519, nullptr,
                                               reinterpret_cast<const unsigned char*>(seed.data()), seed.size());
  if (key == nullptr) throw KeyError("not an Ed25519 private key: " + openssl_reason());
  auto owned = own(key);
  PublicKey pub = public_half(key);
  return SigningKey(std::move(owned), std::move(pub));
}

std::string SigningKey::sign(std::string_view message) const {
  MdCtx ctx(EVP_MD_CTX_new(), EVP_MD_CTX_free);
  std::string signature(kEd25519SignatureBytes, '\0');
  std::size_t length = signature.size();
  if (!ctx || EVP_DigestSignInit(ctx.get(), nullptr, nullptr, nullptr, key_.get()) != 1 ||
      EVP_DigestSign(ctx.get(), reinterpret_cast<unsigned char*>(signature.data()), &length,
                     reinterpret_cast<const unsigned char*>(message.data()), message.size()) != 1 ||
      length != kEd25519SignatureBytes)
    throw KeyError("Ed25519 signing failed: " + openssl_reason());
  return signature;
}

std::string SigningKey::pem() const {
  Bio bio(BIO_new(BIO_s_mem()), BIO_free);
  if (!bio || PEM_write_bio_PrivateKey(bio.get(), key_.get(), nullptr, nullptr, 0, nullptr, nullptr) != 1)
    throw KeyError("cannot write the private key: " + openssl_reason());
  return bio_text(bio.get());
}

// ---- base64 ----

std::string base64_encode(std::string_view bytes) {
  static constexpr char kAlphabet[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string out;
  out.reserve((bytes.size() + 2) / 3 * 4);
  std::size_t i = 0;
  const auto at = [&](std::size_t k) { return static_cast<unsigned char>(bytes[k]); };
  for (; i + 3 <= bytes.size(); i += 3) {
    const unsigned v = (at(i) << 16) | (at(i + 1) << 8) | at(i + 2);
    for (int s = 18; s >= 0; s -= 6) out.push_back(kAlphabet[(v >> s) & 0x3f]);
  }
  if (const std::size_t rest = bytes.size() - i; rest > 0) {
    const unsigned v = (at(i) << 16) | (rest == 2 ? at(i + 1) << 8 : 0u);
    out.push_back(kAlphabet[(v >> 18) & 0x3f]);
    out.push_back(kAlphabet[(v >> 12) & 0x3f]);
    out.push_back(rest == 2 ? kAlphabet[(v >> 6) & 0x3f] : '=');
    out.push_back('=');
  }
  return out;
}

std::optional<std::string> base64_decode(std::string_view text) {
  if (text.size() % 4 != 0) return std::nullopt;
  const auto value = [](char c) -> int {
    if (c >= 'A' && c <= 'Z') return c - 'A';
    if (c >= 'a' && c <= 'z') return c - 'a' + 26;
    if (c >= '0' && c <= '9') return c - '0' + 52;
    if (c == '+') return 62;
    if (c == '/') return 63;
    return -1;
  };
  std::string out;
  out.reserve(text.size() / 4 * 3);
  for (std::size_t i = 0; i < text.size(); i += 4) {
    const bool last = i + 4 == text.size();
    const int pad = last ? (text[i + 3] == '=') + (text[i + 2] == '=' && text[i + 3] == '=') : 0;
    unsigned v = 0;
    for (std::size_t k = 0; k < 4; ++k) {
      if (k >= 4 - static_cast<std::size_t>(pad)) {
        v <<= 6;
        continue;
      }
      const int d = value(text[i + k]);
      if (d < 0) return std::nullopt;
      v = (v << 6) | static_cast<unsigned>(d);
    }
    out.push_back(static_cast<char>((v >> 16) & 0xff));
    if (pad < 2) out.push_back(static_cast<char>((v >> 8) & 0xff));
    if (pad < 1) out.push_back(static_cast<char>(v & 0xff));
    // Non-canonical padding bits (e.g. "QR==") would let two texts stand for one value.
    if ((pad == 1 && (v & 0xff) != 0) || (pad == 2 && (v & 0xffff) != 0)) return std::nullopt;
  }
  return out;
}

}  // namespace compass::db
